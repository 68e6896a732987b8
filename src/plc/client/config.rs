//! The writer's settings: the `[plc.client]` table of an rt-config file
//! (durations in milliseconds, `*_ms` keys), checked as it is read.

use crate::plc::registers::RegisterMapConfig;
use serde::Deserialize;
use std::net::SocketAddr;
use std::time::Duration;

/// Writer settings. Deserializes from the `[plc.client]` table of an
/// rt-config file (durations in milliseconds, `*_ms` keys).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(try_from = "PlcClientToml")]
pub struct PlcClientConfig {
    /// The PLC's `MB_SERVER` address, e.g. 192.168.0.1:502.
    pub addr: SocketAddr,
    /// Modbus unit identifier (an S7 `MB_SERVER` usually ignores it; 255 or 1).
    pub unit_id: u8,
    /// Bound on one request (write or read) until its reply.
    pub request_timeout: Duration,
    pub connect_timeout: Duration,
    /// First wait before reconnecting after a failure; doubles per failure...
    pub backoff_min: Duration,
    /// ...up to this (keep it ≤ 1 s: writes must resume within 1 s of the PLC
    /// coming back; a connect attempt is one SYN). Reset by the first acknowledged write.
    pub backoff_max: Duration,
    /// Rewrite the block at least this often without a new measurement.
    pub max_quiet_period: Duration,
    /// A measurement captured longer ago than this is sent with valid clear.
    pub stale_after: Duration,
    /// Poll the PLC's command word this often; None: no command handshake.
    pub command_poll_interval: Option<Duration>,
    pub map: RegisterMapConfig,
}

impl PlcClientConfig {
    /// Defaults for everything but the PLC's address.
    pub fn new(addr: SocketAddr) -> Self {
        PlcClientConfig {
            addr,
            unit_id: 1,
            request_timeout: Duration::from_millis(200),
            connect_timeout: Duration::from_millis(1000),
            backoff_min: Duration::from_millis(100),
            backoff_max: Duration::from_millis(500),
            max_quiet_period: Duration::from_millis(100),
            stale_after: Duration::from_millis(500),
            command_poll_interval: Some(Duration::from_millis(100)),
            map: RegisterMapConfig::default(),
        }
    }

    pub fn validate(&self) -> Result<(), String> {
        self.map.validate()?;
        let nonzero = [
            ("request_timeout_ms", self.request_timeout),
            ("connect_timeout_ms", self.connect_timeout),
            ("backoff_min_ms", self.backoff_min),
            ("max_quiet_period_ms", self.max_quiet_period),
            ("stale_after_ms", self.stale_after),
        ];
        for (k, v) in nonzero {
            if v.is_zero() {
                return Err(format!("plc.client.{k} must be > 0"));
            }
        }
        if self.backoff_max < self.backoff_min {
            return Err("plc.client.backoff_max_ms must be >= backoff_min_ms".into());
        }
        Ok(())
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct PlcClientToml {
    addr: String,
    #[serde(default = "d_unit")]
    unit_id: u8,
    #[serde(default = "d_req")]
    request_timeout_ms: u64,
    #[serde(default = "d_conn")]
    connect_timeout_ms: u64,
    #[serde(default = "d_bmin")]
    backoff_min_ms: u64,
    #[serde(default = "d_bmax")]
    backoff_max_ms: u64,
    #[serde(default = "d_quiet")]
    max_quiet_period_ms: u64,
    #[serde(default = "d_stale")]
    stale_after_ms: u64,
    /// 0 disables the command handshake.
    #[serde(default = "d_poll")]
    command_poll_interval_ms: u64,
    #[serde(default)]
    map: RegisterMapConfig,
}
fn d_unit() -> u8 {
    1
}
fn d_req() -> u64 {
    200
}
fn d_conn() -> u64 {
    1000
}
fn d_bmin() -> u64 {
    100
}
fn d_bmax() -> u64 {
    500
}
fn d_quiet() -> u64 {
    100
}
fn d_stale() -> u64 {
    500
}
fn d_poll() -> u64 {
    100
}

impl TryFrom<PlcClientToml> for PlcClientConfig {
    type Error = String;
    fn try_from(t: PlcClientToml) -> Result<Self, String> {
        let addr: SocketAddr = t
            .addr
            .parse()
            .map_err(|e| format!("plc.client.addr = {:?}: {e} (expected IP:PORT, e.g. \"192.168.0.1:502\")", t.addr))?;
        let ms = Duration::from_millis;
        let c = PlcClientConfig {
            addr,
            unit_id: t.unit_id,
            request_timeout: ms(t.request_timeout_ms),
            connect_timeout: ms(t.connect_timeout_ms),
            backoff_min: ms(t.backoff_min_ms),
            backoff_max: ms(t.backoff_max_ms),
            max_quiet_period: ms(t.max_quiet_period_ms),
            stale_after: ms(t.stale_after_ms),
            command_poll_interval: (t.command_poll_interval_ms > 0).then(|| ms(t.command_poll_interval_ms)),
            map: t.map,
        };
        c.validate()?;
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_from_toml() {
        #[derive(Deserialize)]
        struct Doc {
            client: PlcClientConfig,
        }
        let d: Doc = toml::from_str(
            "[client]\naddr = \"192.168.0.1:502\"\nrequest_timeout_ms = 50\ncommand_poll_interval_ms = 0\n[client.map]\nbase = 10\nword_order = \"cdab\"\n",
        )
        .unwrap();
        assert_eq!(d.client.addr, "192.168.0.1:502".parse().unwrap());
        assert_eq!(d.client.request_timeout, Duration::from_millis(50));
        assert_eq!(d.client.stale_after, Duration::from_millis(500));
        assert_eq!(d.client.command_poll_interval, None);
        assert_eq!(d.client.map.base, 10);
        let e = toml::from_str::<Doc>("[client]\naddr = \"plc:502\"\n").err().unwrap().to_string();
        assert!(e.contains("plc.client.addr"), "{e}");
        assert!(toml::from_str::<Doc>("[client]\naddr = \"1.2.3.4:502\"\nstale_after_ms = 0\n").is_err());
        assert!(toml::from_str::<Doc>("[client]\naddr = \"1.2.3.4:502\"\ntimeout = 1\n").is_err());
    }
}
