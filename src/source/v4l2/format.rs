//! The pixel formats the source can convert, and the choice among what a
//! camera offers.

use serde::Serialize;
use v4l::FourCC;

/// Pixel formats this source can convert.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum PixelFormat {
    Grey,
    Yuyv,
}

impl PixelFormat {
    pub fn fourcc(self) -> FourCC {
        match self {
            PixelFormat::Grey => FourCC::new(b"GREY"),
            PixelFormat::Yuyv => FourCC::new(b"YUYV"),
        }
    }
    pub(super) fn bytes_per_pixel(self) -> u32 {
        match self {
            PixelFormat::Grey => 1,
            PixelFormat::Yuyv => 2,
        }
    }
}

/// Choose among the formats a camera offers: GREY, then YUYV; MJPEG-only and
/// anything else are refused.
pub fn choose_format(offered: &[[u8; 4]]) -> Result<PixelFormat, FormatRefusal> {
    if offered.contains(b"GREY") {
        return Ok(PixelFormat::Grey);
    }
    if offered.contains(b"YUYV") {
        return Ok(PixelFormat::Yuyv);
    }
    if !offered.is_empty() && offered.iter().all(|f| f == b"MJPG" || f == b"JPEG") {
        return Err(FormatRefusal::MjpegOnly);
    }
    Err(FormatRefusal::NoneUsable)
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FormatRefusal {
    MjpegOnly,
    NoneUsable,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn format_preference() {
        assert_eq!(choose_format(&[*b"YUYV", *b"MJPG", *b"GREY"]), Ok(PixelFormat::Grey));
        assert_eq!(choose_format(&[*b"MJPG", *b"YUYV"]), Ok(PixelFormat::Yuyv));
        assert_eq!(choose_format(&[*b"MJPG"]), Err(FormatRefusal::MjpegOnly));
        assert_eq!(choose_format(&[*b"MJPG", *b"JPEG"]), Err(FormatRefusal::MjpegOnly));
        assert_eq!(choose_format(&[*b"RGB3"]), Err(FormatRefusal::NoneUsable));
        assert_eq!(choose_format(&[]), Err(FormatRefusal::NoneUsable));
    }
}
