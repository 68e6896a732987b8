//! A one-slot handoff of prepared state into a real-time thread, and back out.
//!
//! Swapping the reference while the pipeline runs means every stage that
//! holds state derived from it (the matcher's descriptor table, the
//! tracker's template pyramid, the pose stage's level rotation) must change
//! over, without building anything on its own thread: building allocates and
//! takes milliseconds. So a non-real-time thread builds the new state and
//! *offers* it here, stamped with the epoch it belongs to; the stage *takes*
//! it when the first frame of that epoch reaches it (a non-blocking poll that
//! never allocates), and *retires* its old state the same way, so the old one
//! is dropped (freed) by the builder, not on the stage's thread.

use crossbeam::channel::{bounded, Receiver, Sender, TryRecvError};

pub struct Handoff<T> {
    new_tx: Sender<(u32, T)>,
    new_rx: Receiver<(u32, T)>,
    old_tx: Sender<T>,
    old_rx: Receiver<T>,
}

impl<T> Default for Handoff<T> {
    fn default() -> Self {
        let (new_tx, new_rx) = bounded(1);
        let (old_tx, old_rx) = bounded(1);
        Handoff { new_tx, new_rx, old_tx, old_rx }
    }
}

impl<T: Send> Handoff<T> {
    /// Builder side: offer the state of `epoch`. Gives it back when the slot
    /// still holds an offer nobody took (a swap still in progress).
    pub fn offer(&self, epoch: u32, state: T) -> Result<(), T> {
        self.new_tx.try_send((epoch, state)).map_err(|e| e.into_inner().1)
    }

    /// Builder side: withdraw an offer nobody took (a swap that was abandoned).
    pub fn withdraw(&self) -> Option<(u32, T)> {
        self.new_rx.try_recv().ok()
    }

    /// Stage side: the state of `epoch`, if it is on offer. An offer of
    /// another epoch stays where it is (it is the builder's to withdraw).
    pub fn take(&self, epoch: u32) -> Option<T> {
        match self.new_rx.try_recv() {
            Ok((e, s)) if e == epoch => Some(s),
            Ok(other) => {
                // Not ours: put it back for whom it concerns (the slot is empty
                // now, so this cannot fail while we are the only taker).
                let _ = self.new_tx.try_send(other);
                None
            }
            Err(TryRecvError::Empty | TryRecvError::Disconnected) => None,
        }
    }

    /// Stage side: hand the replaced state back to be dropped off this thread.
    /// If the builder has not collected the previous one yet, it is dropped here.
    pub fn retire(&self, old: T) {
        let _ = self.old_tx.try_send(old);
    }

    /// Builder side: drop whatever the stage retired.
    pub fn collect(&self) {
        while self.old_rx.try_recv().is_ok() {}
    }

    /// Is an offer waiting to be taken?
    pub fn pending(&self) -> bool {
        !self.new_rx.is_empty()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_stage_takes_only_its_epoch_and_retires_the_old_state() {
        let h = Handoff::<Vec<u8>>::default();
        assert!(h.take(2).is_none(), "nothing offered yet");
        h.offer(2, vec![2]).unwrap();
        assert!(h.pending());
        assert_eq!(h.offer(3, vec![3]), Err(vec![3]), "one swap at a time");
        assert!(h.take(1).is_none(), "an offer of another epoch stays");
        assert_eq!(h.take(2), Some(vec![2]));
        assert!(!h.pending());
        h.retire(vec![1]);
        h.collect();
        h.offer(4, vec![4]).unwrap();
        assert_eq!(h.withdraw(), Some((4, vec![4])));
        assert!(h.take(4).is_none());
    }
}
