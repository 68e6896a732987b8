//! Per-point buffers that OpenCV's LK reads and writes in place: allocated
//! once, with an n×1 `Mat` header over them, so a tracked frame makes no FFI
//! call per point and builds no header.

use crate::measure::error::{ensure, MeasureError, Result};
use opencv::core::{self, DataType, Mat};
use opencv::prelude::*;

/// Per-point values that OpenCV reads and writes in place: a buffer
/// allocated once (`MAX_CORRESPONDENCES` elements) with an n×1 `Mat` header
/// over its first `len` elements. LK gets the header, the tracker reads and
/// writes the slice: no per-point FFI call, and no new header per frame (the
/// header is rebuilt only when the number of points changes, at a seed).
pub(super) struct PointBuf<T: DataType + Default> {
    /// From `Box::into_raw`; every access goes through this pointer.
    ptr: *mut T,
    cap: usize,
    pub(super) len: usize,
    /// `len`×1 over `ptr` (an empty Mat when `len` is 0).
    pub(super) mat: Mat,
}

// SAFETY: the buffer is owned by this struct alone (OpenCV only sees it
// during calls made through `&self.mat` / `&mut self.mat`).
unsafe impl<T: DataType + Default + Send> Send for PointBuf<T> {}

impl<T: DataType + Default> PointBuf<T> {
    pub(super) fn new(cap: usize) -> Self {
        let b: Box<[T]> = vec![T::default(); cap].into_boxed_slice();
        PointBuf { ptr: Box::into_raw(b).cast::<T>(), cap, len: 0, mat: Mat::default() }
    }

    /// Use the first `n` elements (rebuilds the header if `n` changed).
    pub(super) fn set_len(&mut self, n: usize) -> Result<()> {
        ensure!(n <= self.cap, MeasureError::TooManyPoints { n, capacity: self.cap });
        if n == self.len {
            return Ok(());
        }
        self.mat = if n == 0 {
            Mat::default()
        } else {
            // SAFETY: `ptr` holds `cap` >= n elements for the life of self; the header does not own them.
            unsafe {
                Mat::new_rows_cols_with_data_unsafe(
                    n as i32,
                    1,
                    T::opencv_type(),
                    self.ptr.cast(),
                    core::Mat_AUTO_STEP,
                )?
            }
        };
        self.len = n;
        Ok(())
    }

    pub(super) fn as_slice(&self) -> &[T] {
        // SAFETY: `len` <= `cap` initialised elements; no OpenCV call runs while the slice lives (borrowck: it borrows self).
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }

    pub(super) fn as_mut_slice(&mut self) -> &mut [T] {
        // SAFETY: as above, exclusively.
        unsafe { std::slice::from_raw_parts_mut(self.ptr, self.len) }
    }

    /// An output LK wrote: fail loudly if OpenCV reallocated it instead of
    /// writing in place (then the buffer would not hold the results).
    pub(super) fn ensure_in_place(&self, what: &'static str) -> Result<()> {
        ensure!(
            self.len == 0 || self.mat.data() == self.ptr.cast::<u8>().cast_const(),
            MeasureError::Reallocated { output: what }
        );
        Ok(())
    }
}

impl<T: DataType + Default> Drop for PointBuf<T> {
    fn drop(&mut self) {
        self.mat = Mat::default();
        // SAFETY: `ptr`/`cap` come from `Box::into_raw` of a boxed slice of `cap` elements.
        unsafe { drop(Box::from_raw(std::ptr::slice_from_raw_parts_mut(self.ptr, self.cap))) };
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Point buffers: OpenCV writes LK's results into them in place, and the header follows the count.
    #[test]
    fn point_buffers_are_written_in_place() {
        let mut b: PointBuf<f32> = PointBuf::new(8);
        b.set_len(5).unwrap();
        assert_eq!((b.mat.rows(), b.mat.cols(), b.mat.typ()), (5, 1, core::CV_32FC1));
        b.as_mut_slice().copy_from_slice(&[1.0, 2.0, 3.0, 4.0, 5.0]);
        assert_eq!(*b.mat.at::<f32>(3).unwrap(), 4.0);
        b.ensure_in_place("test").unwrap();
        b.set_len(0).unwrap();
        assert!(b.as_slice().is_empty());
    }
}
