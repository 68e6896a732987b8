#!/usr/bin/env python3
"""A stand-in PLC for tiltcam's integration tests (tests/plc_peers.rs).

A pymodbus ModbusTcpServer with one bank of holding registers at protocol
addresses 0 .. size-1, like an S7 MB_SERVER with its MB_HOLD_REG. tiltcam's
writer writes into it; the test drives it over stdin/stdout, one line each:

  dump                -> REGS <writes> <r0> <r1> ... <r(size-1)>
  decode <abcd|cdab> [base]
                      -> DECODED {json}: the v1 register map decoded here, in
                         Python, independently of tiltcam's own decoder
  set <addr> <value>  -> OK          (the PLC program writes its own register)
  stall <seconds>     -> OK          (every request waits that long: a hung PLC)
  quit                -> BYE, exit

On start it prints "READY <port>". <writes> counts write requests (FC 6, 16,
22, 23) from peers; the test's own set/dump do not count.
"""

import argparse
import asyncio
import json
import logging
import struct
import sys
import threading
import time

from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

WRITE_FCS = (6, 16, 22, 23)

state = {"writes": 0, "stall_until": 0.0, "local": False}


async def action(function_code, start_address, address, count, registers, set_values):
    """Called by pymodbus for every register access (before it is applied)."""
    if state["local"]:
        return None
    delay = state["stall_until"] - time.monotonic()
    if delay > 0:
        await asyncio.sleep(delay)
    if set_values is not None and function_code in WRITE_FCS:
        state["writes"] += 1
    return None


def real(words, order):
    a, b = words
    if order == "cdab":
        a, b = b, a
    return struct.unpack(">f", struct.pack(">HH", a, b))[0]


def u32(words, order):
    a, b = words
    if order == "cdab":
        a, b = b, a
    return (a << 16) | b


def i16(w):
    return w - 0x10000 if w & 0x8000 else w


def decode_v1(r, order):
    """The v1 map of DESIGN.md section 4, from the table, not from tiltcam's code."""
    return {
        "map_version": r[0],
        "status": r[1],
        "alarm_code": r[2],
        "heartbeat": r[3],
        "tilt_x_centideg": i16(r[4]),
        "tilt_y_centideg": i16(r[5]),
        "tilt_x_real": real(r[6:8], order),
        "tilt_y_real": real(r[8:10], order),
        "sigma_x_millideg": r[10],
        "sigma_y_millideg": r[11],
        "frame_seq": u32(r[12:14], order),
        "latency_us": u32(r[14:16], order),
        "invalid_reason": r[16],
        "inliers": r[17],
        "reserved": [r[18], r[19]],
        "command": r[20],
        "command_result": r[21],
    }


async def read_all(server, size):
    """(writes so far, registers), taken together on the event loop."""
    state["local"] = True
    try:
        regs = list(await server.context.async_getValues(0, 3, 0, size))
        return state["writes"], regs
    finally:
        state["local"] = False


async def write_local(server, addr, value):
    state["local"] = True
    try:
        await server.context.async_setValues(0, 6, addr, [value])
    finally:
        state["local"] = False


def out(line):
    sys.stdout.write(line + "\n")
    sys.stdout.flush()


def command_loop(loop, server, size, stop):
    for raw in sys.stdin:
        parts = raw.split()
        if not parts:
            continue
        cmd = parts[0]
        try:
            if cmd == "dump":
                writes, regs = asyncio.run_coroutine_threadsafe(read_all(server, size), loop).result(10)
                out("REGS %d %s" % (writes, " ".join(str(v) for v in regs)))
            elif cmd == "decode":
                order = parts[1] if len(parts) > 1 else "abcd"
                base = int(parts[2]) if len(parts) > 2 else 0
                writes, regs = asyncio.run_coroutine_threadsafe(read_all(server, size), loop).result(10)
                d = decode_v1(regs[base : base + 22], order)
                d["writes"] = writes
                out("DECODED " + json.dumps(d))
            elif cmd == "set":
                asyncio.run_coroutine_threadsafe(write_local(server, int(parts[1]), int(parts[2])), loop).result(10)
                out("OK")
            elif cmd == "stall":
                state["stall_until"] = time.monotonic() + float(parts[1])
                out("OK")
            elif cmd == "quit":
                out("BYE")
                break
            else:
                out("ERR unknown command " + cmd)
        except Exception as e:  # report, keep serving
            out("ERR %r" % (e,))
    loop.call_soon_threadsafe(stop.set)


async def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--host", default="127.0.0.1")
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--size", type=int, default=64, help="holding registers 0..size-1")
    args = ap.parse_args()
    logging.basicConfig(level=logging.ERROR, stream=sys.stderr)
    # Late replies on connections the writer abandoned (the hung-PLC test) make
    # pymodbus log errors with frame dumps; the test asserts the behaviour.
    logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

    device = SimDevice(
        id=0,  # answers every unit id
        simdata=[SimData(0, values=[0] * args.size, datatype=DataType.REGISTERS)],
        action=action,
    )
    server = ModbusTcpServer(device, address=(args.host, args.port))
    await server.serve_forever(background=True)
    loop = asyncio.get_running_loop()
    stop = asyncio.Event()
    threading.Thread(target=command_loop, args=(loop, server, args.size, stop), daemon=True).start()
    out("READY %d" % args.port)
    await stop.wait()
    await server.shutdown()


if __name__ == "__main__":
    asyncio.run(main())
