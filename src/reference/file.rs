//! The reference keyframe file (`reference.tkf`): what `tiltcam reference`
//! writes and the appliance loads — the level platform's ORB features with
//! their 3D points on the plane, the plane pose, the undistorted reference
//! image, and the calibration and ORB settings it was made with (so a
//! keyframe is never used with another calibration by mistake).
//!
//! Binary, little-endian, versioned, with a CRC-32 over everything before it:
//!
//! ```text
//! offset  size  field
//!      0     8  magic "TILTCAMK"
//!      8     4  u32 format version (1)
//!     12     4  u32 header bytes that follow (H; 403; 341 or 337 in older files)
//!     16     H  header:
//!                 camera  u32 width, u32 height, f64 fx fy cx cy, f64 k1 k2 p1 p2 k3
//!                 plane   f64 R[9] (row-major, platform → camera), tvec[3], pivot[3],
//!                         u8 has_extent, f64 extent[4]
//!                 orb     u32 levels, f32 scale_factor, i32 fast_threshold,
//!                         u32 reference_features, u32 grid_cols, u32 grid_rows
//!                 u32 feature count N, u32 image bytes I (= width·height),
//!                 u64 created (unix seconds), [u8; 64] note (UTF-8, zero padded)
//!                 u32 sensor image bytes S (0 or I; absent in 337-byte headers: 0)
//!                 texture bound (absent in 341-byte headers: none): u8 has_bound,
//!                         f64 noise σ, u32 frames, f64 points x y, f64 platform x y,
//!                         u8 has_speckle, f64 speckle x y (degrees)
//!   16+H  52·N  features: f32 u, v (undistorted pixel), f32 x, y, z (platform frame), [u8; 32] descriptor
//!      …     I  the undistorted reference image, row-major 8-bit gray
//!      …     S  the same image as the sensor delivered it (the template for tracking sensor frames)
//!      …     4  u32 CRC-32 (IEEE) of every byte before it
//! ```
//!
//! A newer header (more bytes, same leading fields) is skipped over; a
//! different major layout gets a new version number and is refused by name.

use super::{PlanePose, ReferenceKeyframe, TextureBound};
use crate::camera::files::FileError;
use crate::camera::CameraModel;
use nalgebra::{Rotation3, Vector3};
use std::path::Path;

pub const MAGIC: &[u8; 8] = b"TILTCAMK";
pub const VERSION: u32 = 1;
const HEADER_V1: usize = 8 + 4 * 8 + 5 * 8 + 15 * 8 + 1 + 4 * 8 + 6 * 4 + 4 + 4 + 8 + 64;
/// Version 1's first fields and the sensor image's size.
const HEADER_SENSOR: usize = HEADER_V1 + 4;
/// The texture bound's bytes.
const TEXTURE_BYTES: usize = 1 + 8 + 4 + 2 * 8 + 2 * 8 + 1 + 2 * 8;
/// The header written now: the sensor image's size, then the texture bound.
const HEADER_WRITTEN: usize = HEADER_SENSOR + TEXTURE_BYTES;
const FEATURE_BYTES: usize = 5 * 4 + 32;
/// More features than this is not a file tiltcam wrote.
pub const MAX_FILE_FEATURES: usize = 1 << 20;

/// The ORB settings a keyframe was extracted with.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct OrbSettings {
    pub levels: u32,
    pub scale_factor: f32,
    pub fast_threshold: i32,
    pub reference_features: u32,
    pub grid_cols: u32,
    pub grid_rows: u32,
}

impl OrbSettings {
    /// Differences to the runtime settings that change what ORB finds
    /// (empty: the same detector).
    pub fn differences(&self, r: &OrbSettings) -> Vec<String> {
        let mut d = Vec::new();
        if r.levels != self.levels {
            d.push(format!("orb.levels {} (keyframe) vs {} (rt-config)", self.levels, r.levels));
        }
        if r.levels > 1 && r.scale_factor != self.scale_factor {
            d.push(format!("orb.scale_factor {} vs {}", self.scale_factor, r.scale_factor));
        }
        if r.fast_threshold != self.fast_threshold {
            d.push(format!("orb.fast_threshold {} vs {}", self.fast_threshold, r.fast_threshold));
        }
        d
    }
}

/// A keyframe file's contents.
pub struct KeyframeFile {
    pub camera: CameraModel,
    pub orb: OrbSettings,
    /// Unix seconds at which it was made.
    pub created: u64,
    /// Free text (who/what made it), at most 64 bytes.
    pub note: String,
    pub keyframe: ReferenceKeyframe,
}

/// CRC-32 (IEEE 802.3, reflected, as zlib's crc32).
pub fn crc32(data: &[u8]) -> u32 {
    let mut table = [0u32; 256];
    for (i, t) in table.iter_mut().enumerate() {
        let mut c = i as u32;
        for _ in 0..8 {
            c = if c & 1 != 0 { 0xEDB8_8320 ^ (c >> 1) } else { c >> 1 };
        }
        *t = c;
    }
    let mut c = 0xFFFF_FFFFu32;
    for &b in data {
        c = table[((c ^ b as u32) & 0xFF) as usize] ^ (c >> 8);
    }
    c ^ 0xFFFF_FFFF
}

struct W(Vec<u8>);
impl W {
    fn u8(&mut self, v: u8) {
        self.0.push(v);
    }
    fn u32(&mut self, v: u32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn i32(&mut self, v: i32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn u64(&mut self, v: u64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f32(&mut self, v: f32) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
    fn f64(&mut self, v: f64) {
        self.0.extend_from_slice(&v.to_le_bytes());
    }
}

/// Serialize a keyframe file.
pub fn to_bytes(f: &KeyframeFile) -> Vec<u8> {
    let k = &f.keyframe;
    // The sensor image only when it is the image's size (a re-reference has none).
    let sensor: &[u8] = if k.sensor_image.len() == k.image.len() { &k.sensor_image } else { &[] };
    let mut w = W(Vec::with_capacity(16 + HEADER_WRITTEN + k.len() * FEATURE_BYTES + k.image.len() + sensor.len() + 4));
    w.0.extend_from_slice(MAGIC);
    w.u32(VERSION);
    w.u32(HEADER_WRITTEN as u32);
    let c = &f.camera;
    w.u32(c.width);
    w.u32(c.height);
    for v in [c.fx, c.fy, c.cx, c.cy] {
        w.f64(v);
    }
    for v in c.dist {
        w.f64(v);
    }
    // the matrix itself, so the loaded keyframe measures bit for bit as the built one
    let m = k.plane.r_ref.matrix();
    for r in 0..3 {
        for c in 0..3 {
            w.f64(m[(r, c)]);
        }
    }
    for v in [k.plane.t_ref.x, k.plane.t_ref.y, k.plane.t_ref.z, k.plane.pivot.x, k.plane.pivot.y, k.plane.pivot.z] {
        w.f64(v);
    }
    w.u8(k.plane.extent.is_some() as u8);
    for v in k.plane.extent.unwrap_or([0.0; 4]) {
        w.f64(v);
    }
    let o = &f.orb;
    w.u32(o.levels);
    w.f32(o.scale_factor);
    w.i32(o.fast_threshold);
    w.u32(o.reference_features);
    w.u32(o.grid_cols);
    w.u32(o.grid_rows);
    w.u32(k.len() as u32);
    w.u32(k.image.len() as u32);
    w.u64(f.created);
    let mut note = [0u8; 64];
    let nb = f.note.as_bytes();
    // cut at a char boundary so the note stays UTF-8
    let mut n = nb.len().min(64);
    while !f.note.is_char_boundary(n) {
        n -= 1;
    }
    note[..n].copy_from_slice(&nb[..n]);
    w.0.extend_from_slice(&note);
    w.u32(sensor.len() as u32);
    write_texture(&mut w, k.texture.as_ref());
    debug_assert_eq!(w.0.len(), 16 + HEADER_WRITTEN);
    for i in 0..k.len() {
        w.f32(k.pixels[i][0]);
        w.f32(k.pixels[i][1]);
        for v in k.points[i] {
            w.f32(v);
        }
        w.0.extend_from_slice(&k.descriptors[i]);
    }
    w.0.extend_from_slice(&k.image);
    w.0.extend_from_slice(sensor);
    let crc = crc32(&w.0);
    w.u32(crc);
    w.0
}

fn write_texture(w: &mut W, t: Option<&TextureBound>) {
    w.u8(t.is_some() as u8);
    let none =
        TextureBound { noise_sigma: 0.0, frames: 0, points_deg: [0.0; 2], platform_deg: [0.0; 2], speckle_deg: None };
    let t = t.unwrap_or(&none);
    w.f64(t.noise_sigma);
    w.u32(t.frames);
    for v in t.points_deg.iter().chain(&t.platform_deg) {
        w.f64(*v);
    }
    w.u8(t.speckle_deg.is_some() as u8);
    for v in t.speckle_deg.unwrap_or([0.0; 2]) {
        w.f64(v);
    }
}

fn read_texture(r: &mut R) -> Result<Option<TextureBound>, FileError> {
    let has = r.u8("the texture bound")?;
    let noise_sigma = r.f64("the texture bound's noise")?;
    let frames = r.u32("the texture bound's frames")?;
    let mut v = [0.0; 4];
    for x in v.iter_mut() {
        *x = r.f64("the texture bound")?;
    }
    let has_speckle = r.u8("the speckle bound")?;
    let speckle = [r.f64("the speckle bound")?, r.f64("the speckle bound")?];
    if has > 1 || has_speckle > 1 {
        return Err(r.err("the texture bound's flags are not 0 or 1: the file is damaged — re-run `tiltcam reference`"));
    }
    Ok((has == 1).then_some(TextureBound {
        noise_sigma,
        frames,
        points_deg: [v[0], v[1]],
        platform_deg: [v[2], v[3]],
        speckle_deg: (has_speckle == 1).then_some(speckle),
    }))
}

struct R<'a> {
    b: &'a [u8],
    at: usize,
    file: &'a str,
}

impl<'a> R<'a> {
    fn err(&self, msg: impl Into<String>) -> FileError {
        FileError::new(self.file, None, None, msg)
    }
    fn take(&mut self, n: usize, what: &str) -> Result<&'a [u8], FileError> {
        if self.b.len() - self.at < n {
            return Err(self.err(format!("truncated at byte {} while reading {what} ({} bytes in the file) — the file was cut short: copy it again or re-run `tiltcam reference`", self.at, self.b.len())));
        }
        let s = &self.b[self.at..self.at + n];
        self.at += n;
        Ok(s)
    }
    fn u8(&mut self, what: &str) -> Result<u8, FileError> {
        Ok(self.take(1, what)?[0])
    }
    fn u32(&mut self, what: &str) -> Result<u32, FileError> {
        Ok(u32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn i32(&mut self, what: &str) -> Result<i32, FileError> {
        Ok(i32::from_le_bytes(self.take(4, what)?.try_into().unwrap()))
    }
    fn u64(&mut self, what: &str) -> Result<u64, FileError> {
        Ok(u64::from_le_bytes(self.take(8, what)?.try_into().unwrap()))
    }
    fn f32(&mut self, what: &str) -> Result<f32, FileError> {
        let v = f32::from_le_bytes(self.take(4, what)?.try_into().unwrap());
        if !v.is_finite() {
            return Err(self.err(format!("{what}: not a finite number at byte {}", self.at - 4)));
        }
        Ok(v)
    }
    fn f64(&mut self, what: &str) -> Result<f64, FileError> {
        let v = f64::from_le_bytes(self.take(8, what)?.try_into().unwrap());
        if !v.is_finite() {
            return Err(self.err(format!("{what}: not a finite number at byte {}", self.at - 8)));
        }
        Ok(v)
    }
}

/// Parse a keyframe file's bytes; `file` names it in errors.
pub fn from_bytes(b: &[u8], file: &str) -> Result<KeyframeFile, FileError> {
    let mut r = R { b, at: 0, file };
    let magic = r.take(8, "the magic number").map_err(|_| {
        FileError::new(
            file,
            None,
            None,
            format!("not a tiltcam reference keyframe ({} bytes; a keyframe starts with \"TILTCAMK\")", b.len()),
        )
    })?;
    if magic != MAGIC {
        return Err(r.err("not a tiltcam reference keyframe (it does not start with \"TILTCAMK\"): give the .tkf file `tiltcam reference` wrote, not the image or reference.yaml"));
    }
    let version = r.u32("the version")?;
    if version != VERSION {
        return Err(r.err(format!("keyframe format version {version}; this tiltcam reads version {VERSION} — re-run `tiltcam reference` with this tiltcam")));
    }
    // The checksum first: everything else then reads trusted bytes.
    if b.len() < 16 + 4 {
        return Err(r.err(format!("truncated: {} bytes", b.len())));
    }
    let stored = u32::from_le_bytes(b[b.len() - 4..].try_into().unwrap());
    let header_len = r.u32("the header length")? as usize;
    if header_len < HEADER_V1 {
        return Err(r.err(format!("header of {header_len} bytes is shorter than version {VERSION}'s {HEADER_V1}")));
    }
    let header_end = 16 + header_len;
    let field = |name: &str| name.to_string();
    let width = r.u32("image width")?;
    let height = r.u32("image height")?;
    let fx = r.f64("fx")?;
    let fy = r.f64("fy")?;
    let cx = r.f64("cx")?;
    let cy = r.f64("cy")?;
    let mut dist = [0.0; 5];
    for (i, d) in dist.iter_mut().enumerate() {
        *d = r.f64(&field(["k1", "k2", "p1", "p2", "k3"][i]))?;
    }
    let mut rm = [0.0; 9];
    for v in rm.iter_mut() {
        *v = r.f64("plane rotation")?;
    }
    let mut pose = [0.0; 6];
    for (i, v) in pose.iter_mut().enumerate() {
        *v = r.f64(&field(["plane_tvec", "plane_tvec", "plane_tvec", "pivot", "pivot", "pivot"][i]))?;
    }
    let has_extent = r.u8("has_extent")?;
    let mut extent = [0.0; 4];
    for v in extent.iter_mut() {
        *v = r.f64("platform_extent")?;
    }
    let orb = OrbSettings {
        levels: r.u32("orb levels")?,
        scale_factor: r.f32("orb scale_factor")?,
        fast_threshold: r.i32("orb fast_threshold")?,
        reference_features: r.u32("orb reference_features")?,
        grid_cols: r.u32("orb grid_cols")?,
        grid_rows: r.u32("orb grid_rows")?,
    };
    let n = r.u32("the feature count")? as usize;
    let image_len = r.u32("the image size")? as usize;
    let created = r.u64("created")?;
    let note_b = r.take(64, "the note")?;
    let note = String::from_utf8_lossy(&note_b[..note_b.iter().position(|&c| c == 0).unwrap_or(64)]).into_owned();
    let sensor_len = if header_len >= HEADER_SENSOR { r.u32("the sensor image size")? as usize } else { 0 };
    let texture = if header_len >= HEADER_WRITTEN { read_texture(&mut r)? } else { None };
    if header_end > b.len() {
        return Err(r.err(format!("truncated: the header says {header_len} bytes but the file has {}", b.len())));
    }
    r.at = header_end;
    let expect = header_end + n.saturating_mul(FEATURE_BYTES) + image_len + sensor_len + 4;
    if n > MAX_FILE_FEATURES || sensor_len > image_len || b.len() != expect {
        return Err(r.err(format!("{} bytes, but its header ({n} features, a {image_len}-byte image, a {sensor_len}-byte sensor image) says {expect} — the file is truncated or damaged: copy it again or re-run `tiltcam reference`", b.len())));
    }
    let crc = crc32(&b[..b.len() - 4]);
    if crc != stored {
        return Err(r.err(format!("checksum mismatch (stored {stored:08x}, computed {crc:08x}): the file is damaged — copy it again or re-run `tiltcam reference`")));
    }
    if width == 0 || height == 0 || image_len != width as usize * height as usize {
        return Err(r.err(format!("image of {image_len} bytes does not fit the camera's {width}x{height}")));
    }
    if sensor_len != 0 && sensor_len != image_len {
        return Err(r.err(format!("sensor image of {sensor_len} bytes does not fit the camera's {width}x{height}")));
    }
    if !(fx > 0.0 && fy > 0.0) {
        return Err(r.err(format!("focal lengths must be > 0, found fx {fx}, fy {fy}")));
    }
    if pose[2] <= 0.0 {
        return Err(
            r.err(format!("plane_tvec: the platform must be in front of the camera (tz > 0), found {}", pose[2]))
        );
    }
    let rot = nalgebra::Matrix3::from_row_slice(&rm);
    if (rot.transpose() * rot - nalgebra::Matrix3::identity()).abs().max() > 1e-9 || rot.determinant() < 0.0 {
        return Err(
            r.err("the plane rotation is not a rotation matrix: the file is damaged — re-run `tiltcam reference`")
        );
    }
    if has_extent > 1 || (has_extent == 1 && !(extent[0] < extent[1] && extent[2] < extent[3])) {
        return Err(r.err(format!("platform_extent: expected xmin < xmax and ymin < ymax, found {extent:?}")));
    }
    let plane = PlanePose {
        r_ref: Rotation3::from_matrix_unchecked(rot),
        t_ref: Vector3::new(pose[0], pose[1], pose[2]),
        pivot: Vector3::new(pose[3], pose[4], pose[5]),
        extent: (has_extent == 1).then_some(extent),
    };
    let camera = CameraModel { width, height, fx, fy, cx, cy, dist };
    let mut kf = ReferenceKeyframe {
        plane,
        intrinsics: camera.intrinsics(),
        width,
        height,
        pixels: Vec::with_capacity(n),
        points: Vec::with_capacity(n),
        descriptors: Vec::with_capacity(n),
        image: Vec::new(),
        sensor_image: Vec::new(),
        texture,
    };
    for i in 0..n {
        let what = format!("feature {i}");
        let (u, v) = (r.f32(&what)?, r.f32(&what)?);
        let (x, y, z) = (r.f32(&what)?, r.f32(&what)?, r.f32(&what)?);
        let d: [u8; 32] = r.take(32, &what)?.try_into().unwrap();
        kf.pixels.push([u, v]);
        kf.points.push([x, y, z]);
        kf.descriptors.push(d);
    }
    kf.image = r.take(image_len, "the reference image")?.to_vec();
    kf.sensor_image = r.take(sensor_len, "the sensor image")?.to_vec();
    Ok(KeyframeFile { camera, orb, created, note, keyframe: kf })
}

pub fn write_keyframe(path: &Path, f: &KeyframeFile) -> Result<(), FileError> {
    // Whole or not at all (fsync, rename): a running appliance or the next
    // start never reads half a file, even after a crash mid-write.
    let err = |e: std::io::Error| FileError::new(path.display().to_string(), None, None, format!("cannot write: {e}"));
    crate::rt::files::write_atomic(path, &to_bytes(f)).map_err(err)
}

pub fn read_keyframe(path: &Path) -> Result<KeyframeFile, FileError> {
    let b = std::fs::read(path).map_err(|e| FileError::io(path, &e))?;
    from_bytes(&b, &path.display().to_string())
}

impl KeyframeFile {
    /// Refuse a keyframe made with another calibration than `cam`.
    pub fn check_camera(&self, cam: &CameraModel, file: &str) -> Result<(), FileError> {
        let c = &self.camera;
        if (c.width, c.height) != (cam.width, cam.height) {
            return Err(FileError::new(
                file,
                None,
                None,
                format!(
                    "made for a {}x{} camera, but the camera is {}x{} — re-run `tiltcam reference` with this camera",
                    c.width, c.height, cam.width, cam.height
                ),
            ));
        }
        let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(b.abs()).max(1.0);
        let same = close(c.fx, cam.fx)
            && close(c.fy, cam.fy)
            && close(c.cx, cam.cx)
            && close(c.cy, cam.cy)
            && c.dist.iter().zip(cam.dist).all(|(a, b)| close(*a, b));
        if !same {
            return Err(FileError::new(
                file,
                None,
                None,
                format!(
                    "made with another calibration (fx {:.3} fy {:.3} cx {:.3} cy {:.3}; the camera file says fx {:.3} fy {:.3} cx {:.3} cy {:.3}) — after a new calibration, re-run `tiltcam reference`",
                    c.fx, c.fy, c.cx, c.cy, cam.fx, cam.fy, cam.cx, cam.cy
                ),
            ));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> KeyframeFile {
        let camera = CameraModel::study();
        let plane = PlanePose::from_rvec_tvec(
            [2.7, -0.01, -0.04],
            [0.0, 0.0, 0.9],
            [0.01, 0.0, 0.0],
            Some([-0.25, 0.25, -0.2, 0.2]),
        );
        let n = 50;
        let kf = ReferenceKeyframe {
            plane,
            intrinsics: camera.intrinsics(),
            width: camera.width,
            height: camera.height,
            pixels: (0..n).map(|i| [i as f32 * 3.5, 100.25 + i as f32]).collect(),
            points: (0..n).map(|i| [i as f32 * 0.001 - 0.02, 0.05, 0.0]).collect(),
            descriptors: (0..n).map(|i| [i as u8; 32]).collect(),
            image: (0..camera.width * camera.height).map(|i| (i % 251) as u8).collect(),
            sensor_image: (0..camera.width * camera.height).map(|i| (i % 241) as u8).collect(),
            texture: Some(TextureBound {
                noise_sigma: 2.25,
                frames: 8,
                points_deg: [0.003, 0.002],
                platform_deg: [0.001, 0.0008],
                speckle_deg: Some([0.0004, 0.0003]),
            }),
        };
        KeyframeFile {
            camera,
            orb: OrbSettings {
                levels: 1,
                scale_factor: 1.2,
                fast_threshold: 20,
                reference_features: 1000,
                grid_cols: 16,
                grid_rows: 9,
            },
            created: 1_700_000_000,
            note: "test ✓".into(),
            keyframe: kf,
        }
    }

    #[test]
    fn crc32_is_zlibs() {
        assert_eq!(crc32(b"123456789"), 0xCBF4_3926);
        assert_eq!(crc32(b""), 0);
    }

    #[test]
    fn keyframe_file_round_trip_is_exact() {
        let f = sample();
        let b = to_bytes(&f);
        let g = from_bytes(&b, "reference.tkf").unwrap();
        assert_eq!(g.camera, f.camera);
        assert_eq!(g.orb, f.orb);
        assert_eq!((g.created, g.note.as_str()), (f.created, "test ✓"));
        let (a, k) = (&f.keyframe, &g.keyframe);
        assert_eq!(
            (k.pixels.clone(), k.points.clone(), k.descriptors.clone()),
            (a.pixels.clone(), a.points.clone(), a.descriptors.clone())
        );
        assert_eq!(k.image, a.image);
        assert_eq!(k.sensor_image, a.sensor_image);
        assert_eq!(k.texture, a.texture);
        assert_eq!(k.plane.t_ref, a.plane.t_ref);
        assert_eq!(k.plane.extent, a.plane.extent);
        assert_eq!(k.plane.r_ref, a.plane.r_ref);
        assert_eq!(k.intrinsics, a.intrinsics);
        g.check_camera(&CameraModel::study(), "reference.tkf").unwrap();
    }

    /// `f` as an older version wrote it: the header cut to its first
    /// `header` bytes (the newer fields are at its end), the CRC made again.
    fn with_older_header(f: &KeyframeFile, header: usize) -> Vec<u8> {
        let mut b = to_bytes(f);
        b.drain(16 + header..16 + HEADER_WRITTEN);
        b[12..16].copy_from_slice(&(header as u32).to_le_bytes());
        let n = b.len() - 4;
        let crc = crc32(&b[..n]);
        b[n..].copy_from_slice(&crc.to_le_bytes());
        b
    }

    #[test]
    fn first_files_without_a_sensor_image_still_read() {
        let mut f = sample();
        f.keyframe.sensor_image.clear();
        // The first files: a 337-byte header without the sensor image's size.
        let g = from_bytes(&with_older_header(&f, HEADER_V1), "old.tkf").unwrap();
        assert_eq!(g.keyframe.image, f.keyframe.image);
        assert!(g.keyframe.sensor_image.is_empty());
        assert_eq!(g.keyframe.texture, None);
    }

    #[test]
    fn files_without_a_texture_bound_still_read() {
        let f = sample();
        // The files before the texture bound: a 341-byte header.
        let g = from_bytes(&with_older_header(&f, HEADER_SENSOR), "old.tkf").unwrap();
        assert_eq!(g.keyframe.sensor_image, f.keyframe.sensor_image);
        assert_eq!(g.keyframe.texture, None);
    }

    #[test]
    fn damaged_files_are_refused_with_a_reason() {
        let b = to_bytes(&sample());
        let e = |bytes: &[u8]| from_bytes(bytes, "ref.tkf").err().expect("refused").to_string();
        assert!(e(b"%YAML:1.0\n---\nimage: x.png\n").contains("not a tiltcam reference keyframe"));
        assert!(e(&b[..5]).contains("not a tiltcam reference keyframe"));
        let mut v2 = b.clone();
        v2[8] = 2;
        assert_eq!(e(&v2), "ref.tkf: keyframe format version 2; this tiltcam reads version 1 — re-run `tiltcam reference` with this tiltcam");
        let cut = e(&b[..b.len() - 1000]);
        assert!(cut.contains("truncated or damaged"), "{cut}");
        let mut flip = b.clone();
        let mid = flip.len() / 2;
        flip[mid] ^= 0x10;
        assert!(e(&flip).contains("checksum mismatch"), "{}", e(&flip));
        assert!(e(&b[..100]).contains("truncated"), "{}", e(&b[..100]));
        // another calibration is refused
        let f = from_bytes(&b, "ref.tkf").unwrap();
        let mut other = CameraModel::study();
        other.fx += 0.5;
        let m = f.check_camera(&other, "ref.tkf").unwrap_err().to_string();
        assert!(m.contains("made with another calibration") && m.contains("re-run `tiltcam reference`"), "{m}");
        other = CameraModel { width: 640, ..CameraModel::study() };
        assert!(f.check_camera(&other, "ref.tkf").unwrap_err().to_string().contains("made for a 704x396 camera"));
    }
}
