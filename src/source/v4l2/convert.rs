//! The pixel conversions from what the driver delivers to tightly packed
//! 8-bit gray: GREY copied row by row, YUYV's Y plane. Pure and
//! allocation-free, so they are tested without a camera.

/// Why a buffer could not be converted.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum ConvertError {
    #[error("truncated buffer: {got} bytes, {needed} needed for {width}x{height} with stride {stride}")]
    Truncated { needed: usize, got: usize, width: usize, height: usize, stride: usize },
    #[error("stride {stride} is shorter than a row ({row} bytes)")]
    BadStride { stride: usize, row: usize },
    #[error("output buffer holds {got} bytes, {needed} needed")]
    OutputTooSmall { needed: usize, got: usize },
}

/// Bytes a strided image occupies: full strides for all rows but the last,
/// which needs only its pixels (drivers may omit the final row's padding).
fn strided_len(stride: usize, row: usize, height: usize) -> usize {
    if height == 0 {
        0
    } else {
        stride * (height - 1) + row
    }
}

/// Check the buffers, then `gray(line, out_row)` for each line: `row`
/// bytes of `src` in, `w` gray pixels of `out` written.
fn each_row(
    src: &[u8],
    stride: usize,
    row: usize,
    (w, h): (usize, usize),
    out: &mut [u8],
    gray: impl Fn(&[u8], &mut [u8]),
) -> Result<(), ConvertError> {
    if out.len() < w * h {
        return Err(ConvertError::OutputTooSmall { needed: w * h, got: out.len() });
    }
    if h > 1 && stride < row {
        return Err(ConvertError::BadStride { stride, row });
    }
    let needed = strided_len(stride, row, h);
    if src.len() < needed {
        return Err(ConvertError::Truncated { needed, got: src.len(), width: w, height: h, stride });
    }
    for y in 0..h {
        gray(&src[y * stride..y * stride + row], &mut out[y * w..(y + 1) * w]);
    }
    Ok(())
}

/// GREY (8-bit luma) with `stride` bytes per line → tightly packed
/// `width*height` gray in `out`.
pub fn grey_to_gray(
    src: &[u8],
    stride: usize,
    width: usize,
    height: usize,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    each_row(src, stride, width, (width, height), out, |line, o| o.copy_from_slice(line))
}

/// YUYV 4:2:2 (Y0 U Y1 V …) with `stride` bytes per line → the Y plane,
/// tightly packed, in `out`.
pub fn yuyv_to_gray(
    src: &[u8],
    stride: usize,
    width: usize,
    height: usize,
    out: &mut [u8],
) -> Result<(), ConvertError> {
    each_row(src, stride, 2 * width, (width, height), out, |line, o| {
        for (d, px) in o.iter_mut().zip(line.chunks_exact(2)) {
            *d = px[0];
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The test images' gray level at (x, y).
    fn luma(x: usize, y: usize) -> u8 {
        ((x + 7 * y) % 256) as u8
    }

    /// A strided test image of `N` bytes a pixel, `bytes(x, y)` each, padding bytes 0xEE.
    fn strided<const N: usize>(w: usize, h: usize, stride: usize, bytes: impl Fn(usize, usize) -> [u8; N]) -> Vec<u8> {
        let mut v = vec![0xEE; stride * h];
        for y in 0..h {
            for x in 0..w {
                v[y * stride + N * x..][..N].copy_from_slice(&bytes(x, y));
            }
        }
        v
    }

    fn grey_image(w: usize, h: usize, stride: usize) -> Vec<u8> {
        strided(w, h, stride, |x, y| [luma(x, y)])
    }

    /// YUYV with Y the luma, U = 0x80, V = 0x40.
    fn yuyv_image(w: usize, h: usize, stride: usize) -> Vec<u8> {
        strided(w, h, stride, |x, y| [luma(x, y), if x % 2 == 0 { 0x80 } else { 0x40 }])
    }

    fn expected(w: usize, h: usize) -> Vec<u8> {
        (0..h).flat_map(|y| (0..w).map(move |x| luma(x, y))).collect()
    }

    type Convert = fn(&[u8], usize, usize, usize, &mut [u8]) -> Result<(), ConvertError>;

    /// `convert` gives the tight gray frame from `image(w, h, stride)`, for each (w, h, stride).
    fn converts_every_layout(
        convert: Convert,
        image: fn(usize, usize, usize) -> Vec<u8>,
        layouts: &[(usize, usize, usize)],
    ) {
        for &(w, h, stride) in layouts {
            let mut out = vec![0u8; w * h];
            convert(&image(w, h, stride), stride, w, h, &mut out).unwrap();
            assert_eq!(out, expected(w, h), "{w}x{h} stride {stride}");
        }
    }

    #[test]
    fn grey_tight_and_strided() {
        converts_every_layout(
            grey_to_gray,
            grey_image,
            &[(8, 4, 8), (7, 5, 16), (1, 1, 1), (13, 3, 64), (640, 2, 704)],
        );
    }

    #[test]
    fn grey_last_row_without_padding_is_accepted() {
        let (w, h, stride) = (5, 3, 8);
        let src = grey_image(w, h, stride);
        let short = &src[..stride * (h - 1) + w];
        let mut out = vec![0u8; w * h];
        grey_to_gray(short, stride, w, h, &mut out).unwrap();
        assert_eq!(out, expected(w, h));
    }

    #[test]
    fn grey_truncated_is_an_error() {
        let (w, h, stride) = (6, 4, 8);
        let src = grey_image(w, h, stride);
        let mut out = vec![0u8; w * h];
        let e = grey_to_gray(&src[..stride * (h - 1) + w - 1], stride, w, h, &mut out).unwrap_err();
        assert_eq!(e, ConvertError::Truncated { needed: 30, got: 29, width: 6, height: 4, stride: 8 });
        assert!(e.to_string().contains("truncated"));
    }

    #[test]
    fn yuyv_takes_the_y_plane() {
        let layouts = [(8, 4, 16), (7, 5, 14), (7, 5, 20), (1, 1, 2), (640, 2, 1280), (3, 3, 64)];
        converts_every_layout(yuyv_to_gray, yuyv_image, &layouts);
    }

    #[test]
    fn yuyv_truncated_and_bad_stride() {
        let (w, h, stride) = (4, 3, 8);
        let src = yuyv_image(w, h, stride);
        let mut out = vec![0u8; w * h];
        assert!(matches!(
            yuyv_to_gray(&src[..src.len() - 1], stride, w, h, &mut out),
            Err(ConvertError::Truncated { needed: 24, got: 23, .. })
        ));
        assert_eq!(yuyv_to_gray(&src, 6, w, h, &mut out), Err(ConvertError::BadStride { stride: 6, row: 8 }));
        let mut small = vec![0u8; w * h - 1];
        assert!(matches!(yuyv_to_gray(&src, stride, w, h, &mut small), Err(ConvertError::OutputTooSmall { .. })));
    }

    #[test]
    fn conversion_writes_only_the_frame() {
        let (w, h) = (3, 2);
        let src = grey_image(w, h, 4);
        let mut out = vec![0x55u8; w * h + 4];
        grey_to_gray(&src, 4, w, h, &mut out).unwrap();
        assert_eq!(&out[..w * h], &expected(w, h)[..]);
        assert_eq!(&out[w * h..], &[0x55; 4]);
        grey_to_gray(&[], 0, 0, 0, &mut []).unwrap();
    }
}
