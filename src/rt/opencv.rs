//! OpenCV's own worker pool, set once per process.
//!
//! OpenCV would run remap, warps and pyramids on a pool of its own threads
//! (TBB in Debian's build): neither pinned nor accounted, so every stage does
//! its work on its own thread instead. Re-configuring that pool while another
//! thread is inside OpenCV crashes TBB (seen here: a null dereference in
//! libtbb when a second pipeline started while a first was building its
//! reference), so it is set exactly once, before the first OpenCV call: every
//! constructor that wraps OpenCV calls [`single_threaded`] first, and a
//! caller arriving while it runs waits for it.

use std::sync::OnceLock;

static SET: OnceLock<Result<(), (i32, String)>> = OnceLock::new();

/// OpenCV refused to run on the calling thread only.
#[derive(Debug, thiserror::Error)]
#[error("opencv set_num_threads(1)")]
pub struct PoolError(#[source] pub opencv::Error);

/// Make OpenCV run every call on the calling thread (once per process; cheap after).
pub fn single_threaded() -> Result<(), PoolError> {
    // opencv::Error is not Clone: its code and message are kept for every later caller.
    SET.get_or_init(|| opencv::core::set_num_threads(1).map_err(|e| (e.code, e.message)))
        .clone()
        .map_err(|(code, message)| PoolError(opencv::Error::new(code, message)))
}

#[cfg(test)]
mod tests {
    #[test]
    fn opencv_runs_on_the_calling_thread_after_the_first_call_and_stays_so() {
        super::single_threaded().unwrap();
        assert_eq!(opencv::core::get_num_threads().unwrap(), 1);
        // A second call changes nothing (it must never re-configure the pool).
        super::single_threaded().unwrap();
        assert_eq!(opencv::core::get_num_threads().unwrap(), 1);
    }
}
