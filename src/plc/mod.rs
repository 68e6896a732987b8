//! The PLC interface (DESIGN.md §4): the v1 register map, the writer
//! (tiltcam as Modbus TCP client into the PLC's holding registers), and a
//! Modbus TCP server over a register bank (the demo's PLC simulator, and
//! server mode where the PLC polls tiltcam).
pub mod client;
pub mod map;
pub mod registers;
pub mod serve;
pub mod server;

pub use client::{latency_us, LinkState, PlcClientConfig, PlcWriter, WriterCounters, WriterShared, WriterStats};
pub use registers::{decode, encode, BlockInput, DecodedBlock, RegisterMapConfig, WordOrder, BLOCK_LEN, MAP_VERSION};
pub use server::{PlcServer, PlcServerConfig, PlcSimulator, RegisterBank, WritePolicy};
