//! A failure that repeats until it ends (the camera gone, retried every
//! 200 ms): logged the first time, then one line with a count every
//! `every`, and once when it ends, so a year on a shelf with the camera
//! unplugged does not fill the journal.

use std::time::Duration;

/// What to log for one more occurrence.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Log {
    /// The first occurrence: log it in full.
    First,
    /// `every` has passed: log that it goes on, with the occurrences since the last line.
    Again(u64),
    /// Counted, nothing to log.
    Quiet,
}

#[derive(Debug, Clone)]
pub struct Repeated {
    every_ns: u64,
    last_log_ns: Option<u64>,
    since_log: u64,
    total: u64,
}

impl Repeated {
    pub fn new(every: Duration) -> Self {
        Repeated { every_ns: every.as_nanos() as u64, last_log_ns: None, since_log: 0, total: 0 }
    }

    /// One more occurrence at `now_ns`.
    pub fn occurred(&mut self, now_ns: u64) -> Log {
        self.total += 1;
        self.since_log += 1;
        match self.last_log_ns {
            None => {
                self.last_log_ns = Some(now_ns);
                self.since_log = 0;
                Log::First
            }
            Some(t) if now_ns.saturating_sub(t) >= self.every_ns => {
                let n = std::mem::take(&mut self.since_log);
                self.last_log_ns = Some(now_ns);
                Log::Again(n)
            }
            Some(_) => Log::Quiet,
        }
    }

    /// The failure is over: how many times it occurred (None if it never did);
    /// the next occurrence is a first again.
    pub fn ended(&mut self) -> Option<u64> {
        let total = std::mem::take(&mut self.total);
        self.last_log_ns = None;
        self.since_log = 0;
        (total > 0).then_some(total)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn logs_once_then_a_count_per_period_then_the_end() {
        let mut r = Repeated::new(Duration::from_secs(10));
        assert_eq!(r.ended(), None);
        let ms = 1_000_000;
        assert_eq!(r.occurred(0), Log::First);
        let mut quiet = 0;
        let mut again = Vec::new();
        for i in 1..=150u64 {
            match r.occurred(i * 200 * ms) {
                Log::Quiet => quiet += 1,
                Log::Again(n) => again.push(n),
                Log::First => panic!("only once"),
            }
        }
        // 30 s of retries every 200 ms: one line at 10, 20 and 30 s.
        assert_eq!(again, [50, 50, 50]);
        assert_eq!(quiet, 147);
        assert_eq!(r.ended(), Some(151));
        assert_eq!(r.occurred(40_000 * ms), Log::First, "a new episode");
    }
}
