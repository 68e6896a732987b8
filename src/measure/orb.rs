//! The ORB stage: FAST keypoints over a shallow pyramid (the platform barely
//! changes scale), spread over a grid so every part of the platform votes, then
//! rBRIEF descriptors for the kept ones (OpenCV).

use crate::measure::error::{ensure, MeasureError, Result};
use crate::messages::Keypoint;
use opencv::core::{self, KeyPoint, Mat, Ptr, Vector};
use opencv::features2d::{ORB_ScoreType, ORB};
use opencv::prelude::*;
use serde::Deserialize;

#[derive(Debug, Clone, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OrbConfig {
    /// Features kept per frame after grid spreading.
    pub max_features: usize,
    /// Pyramid levels (1 = full resolution only).
    pub levels: i32,
    pub scale_factor: f32,
    pub fast_threshold: i32,
    /// Grid for spreading, columns x rows.
    pub grid_cols: usize,
    pub grid_rows: usize,
    /// Detect this many times `max_features` candidates before spreading.
    pub oversample: usize,
    /// Features taken from the reference image (more than per frame, so
    /// every frame feature finds its partner).
    pub reference_features: usize,
    /// Rank the FAST corners by FAST's own score instead of the Harris
    /// response: ORB then skips computing Harris on the candidates, and as
    /// many matches survive screening (docs/latency.md). The reference and the frames must be
    /// ranked alike (both take this `[orb]`).
    pub fast_score: bool,
    /// Keyframes on sensor frames: ORB runs on the image as the sensor
    /// delivered it, in the sensor box that holds the rectified search box,
    /// and only its keypoints are undistorted (matching, RANSAC and
    /// everything after see rectified pixels as before); the refinement
    /// rectifies only the windows it reads. Saves the keyframe's remap. The
    /// reference's features are then described from its sensor image, when
    /// it has one (`keyframe::reference_for_keyframes`).
    pub sensor_frames: bool,
}

impl OrbConfig {
    /// What a keyframe file records of these settings.
    pub fn settings(&self) -> crate::reference::file::OrbSettings {
        crate::reference::file::OrbSettings {
            levels: self.levels.max(1) as u32,
            scale_factor: self.scale_factor,
            fast_threshold: self.fast_threshold,
            reference_features: self.reference_features as u32,
            grid_cols: self.grid_cols as u32,
            grid_rows: self.grid_rows as u32,
        }
    }
}

impl Default for OrbConfig {
    fn default() -> Self {
        OrbConfig {
            max_features: 600,
            levels: 1,
            scale_factor: 1.2,
            fast_threshold: 8,
            grid_cols: 8,
            grid_rows: 5,
            oversample: 3,
            reference_features: 1000,
            fast_score: true,
            sensor_frames: true,
        }
    }
}

pub struct OrbExtractor {
    orb: Ptr<ORB>,
    cfg: OrbConfig,
    /// Detected keypoints; after spreading, the kept ones (described in place).
    candidates: Vector<KeyPoint>,
    descriptors: Mat,
    order: Vec<u32>,
    cell_count: Vec<u16>,
    taken: Vec<bool>,
    /// Spreading's picks (candidate indices), and the swap bookkeeping:
    /// `pos[i]` = where candidate i is now, `at[p]` = which candidate is at p.
    chosen: Vec<u32>,
    pos: Vec<u32>,
    at: Vec<u32>,
    /// Detect only inside this box (x0, y0, x1, y1, exclusive ends), when set.
    roi: Option<[u32; 4]>,
    /// Keyframes on sensor frames (`sensor_frames`): the lens, to map the
    /// search box into the sensor image and the keypoints out of it.
    sensor: Option<crate::measure::undistort::SensorGeometry>,
}

/// Pixels ORB needs around a keypoint (its patch and FAST's ring): the
/// search box is widened by this, so a feature inside it is described from
/// real pixels.
pub const ORB_BORDER: u32 = 32;

/// `cv::KeyPoint` as OpenCV 4 lays it out (Point2f pt; float size, angle,
/// response; int octave, class_id). The opencv crate boxes every KeyPoint it
/// hands out (one C++ `new` per `Vector::get`, many per keyframe in the
/// spreading sort), so the keypoints are read where OpenCV put them.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq)]
struct RawKeyPoint {
    x: f32,
    y: f32,
    size: f32,
    angle: f32,
    response: f32,
    octave: i32,
    class_id: i32,
}

/// The elements of a `std::vector<cv::KeyPoint>`, in place.
///
/// # Safety
/// libstdc++'s `std::vector<T>` is three pointers (begin, end, end of
/// storage); `check_keypoint_layout` verifies that and `RawKeyPoint` against
/// this very OpenCV when an extractor is built. The slice is valid until `v`
/// is next changed.
unsafe fn keypoints_in_place(v: &Vector<KeyPoint>) -> &[RawKeyPoint] {
    let raw = v.as_raw() as *const [*const RawKeyPoint; 3];
    let (begin, end) = unsafe { ((*raw)[0], (*raw)[1]) };
    if begin.is_null() {
        return &[];
    }
    unsafe { std::slice::from_raw_parts(begin, end.offset_from(begin) as usize) }
}

/// Refuse to run where reading keypoints in place would read garbage.
fn check_keypoint_layout() -> Result<()> {
    let mut v = Vector::<KeyPoint>::new();
    let probe = [(1.5f32, 2.5f32, 31.0f32, 45.0f32, 0.25f32, 3i32, 7i32), (100.0, 200.0, 12.0, -1.0, 9.5, 0, -1)];
    for (x, y, size, angle, response, octave, class_id) in probe {
        v.push(KeyPoint::new_coords(x, y, size, angle, response, octave, class_id)?);
    }
    // SAFETY: this is the check; the slice is only compared, and v lives on.
    let got = unsafe { keypoints_in_place(&v) };
    let want: Vec<RawKeyPoint> = probe
        .iter()
        .map(|&(x, y, size, angle, response, octave, class_id)| RawKeyPoint {
            x,
            y,
            size,
            angle,
            response,
            octave,
            class_id,
        })
        .collect();
    ensure!(
        got == want.as_slice() && std::mem::size_of::<RawKeyPoint>() == 28,
        MeasureError::KeypointLayout { got: format!("{got:?}") }
    );
    Ok(())
}

impl OrbExtractor {
    pub fn new(cfg: &OrbConfig) -> Result<Self> {
        crate::rt::opencv::single_threaded()?;
        check_keypoint_layout()?;
        let orb = ORB::create(
            (cfg.max_features * cfg.oversample.max(1)) as i32,
            cfg.scale_factor,
            cfg.levels.max(1),
            31,
            0,
            2,
            if cfg.fast_score { ORB_ScoreType::FAST_SCORE } else { ORB_ScoreType::HARRIS_SCORE },
            31,
            cfg.fast_threshold,
        )
        .map_err(MeasureError::opencv_while("creating the ORB detector"))?;
        let n = cfg.max_features * cfg.oversample.max(1) + 64;
        Ok(OrbExtractor {
            orb,
            cfg: cfg.clone(),
            candidates: Vector::with_capacity(n),
            descriptors: Mat::default(),
            order: Vec::with_capacity(n * 2),
            cell_count: vec![0; cfg.grid_cols * cfg.grid_rows],
            taken: Vec::with_capacity(n * 2),
            chosen: Vec::with_capacity(n * 2),
            pos: Vec::with_capacity(n * 2),
            at: Vec::with_capacity(n * 2),
            roi: None,
            sensor: None,
        })
    }

    /// The extractor for keyframes: `cfg`, on sensor frames of `cam` when
    /// `cfg.sensor_frames` (the images given to `extract` are then as the
    /// sensor delivered them, the keypoints coming out rectified).
    pub fn for_keyframes(cfg: &OrbConfig, cam: &crate::camera::CameraModel) -> Result<Self> {
        let ex = Self::new(cfg)?;
        Ok(if cfg.sensor_frames { ex.on_sensor_frames(cam) } else { ex })
    }

    /// This extractor on sensor frames of `cam`: `extract` takes images as
    /// the sensor delivered them and gives undistorted keypoints.
    pub fn on_sensor_frames(mut self, cam: &crate::camera::CameraModel) -> Self {
        self.sensor = Some(crate::measure::undistort::SensorGeometry::new(cam));
        self
    }

    /// Detect only where a feature can matter: `bounds` (x0, y0, x1, y1,
    /// exclusive ends; e.g. `Matcher::search_bounds`, where the platform can
    /// be), widened by ORB's own border. FAST, scoring and spreading then
    /// skip the rest of the image. None: the whole image.
    /// On sensor frames `bounds` are rectified pixels, searched in the sensor box that holds them.
    pub fn set_search_bounds(&mut self, bounds: Option<[u32; 4]>) {
        let bounds = match (&self.sensor, bounds) {
            (Some(g), Some(b)) if b[2] > b[0] && b[3] > b[1] => Some(g.sensor_box(b)),
            _ => bounds,
        };
        self.roi = bounds.map(|[x0, y0, x1, y1]| {
            [x0.saturating_sub(ORB_BORDER), y0.saturating_sub(ORB_BORDER), x1 + ORB_BORDER, y1 + ORB_BORDER]
        });
    }

    pub fn config(&self) -> &OrbConfig {
        &self.cfg
    }

    /// The extractor for the reference image: same detector, more features.
    pub fn for_reference(cfg: &OrbConfig) -> Result<Self> {
        let mut c = cfg.clone();
        c.max_features = cfg.reference_features.min(crate::messages::MAX_FEATURES);
        Self::new(&c)
    }

    /// Extract up to `min(max_features, out_kps.len())` features of a gray
    /// image; returns how many were written into `out_kps` / `out_desc`.
    pub fn extract(
        &mut self,
        img: &[u8],
        width: u32,
        height: u32,
        out_kps: &mut [Keypoint],
        out_desc: &mut [[u8; 32]],
    ) -> Result<usize> {
        let full = Mat::new_rows_cols_with_data::<u8>(height as i32, width as i32, img)?;
        // The search box, clipped to this image (keypoints come back relative to it).
        let [x0, y0, x1, y1] = self.roi.map_or([0, 0, width, height], |[x0, y0, x1, y1]| {
            [x0.min(width), y0.min(height), x1.min(width), y1.min(height)]
        });
        let (w, h) = (x1.saturating_sub(x0), y1.saturating_sub(y0));
        if w <= 2 * ORB_BORDER || h <= 2 * ORB_BORDER {
            return Ok(0);
        }
        let mat = Mat::roi(&full, core::Rect::new(x0 as i32, y0 as i32, w as i32, h as i32))?;
        self.candidates.clear();
        self.orb.detect(&mat, &mut self.candidates, &core::no_array())?;
        self.spread(w, h, self.cfg.max_features.min(out_kps.len()))?;
        if self.candidates.is_empty() {
            // A covered lens, a black or saturated frame: nothing to describe
            // (and OpenCV's empty descriptor Mat has no data to read).
            return Ok(0);
        }
        self.orb.compute(&mat, &mut self.candidates, &mut self.descriptors)?;
        // SAFETY: layout checked in `new`; candidates is not changed while `kept` lives.
        let kept = unsafe { keypoints_in_place(&self.candidates) };
        let n = kept.len().min(self.descriptors.rows() as usize).min(out_kps.len());
        if n == 0 {
            return Ok(0);
        }
        let bytes = self.descriptors.data_bytes()?;
        let (wf, hf) = (width as f32, height as f32);
        let mut m = 0;
        for (i, kp) in kept[..n].iter().enumerate() {
            let (mut x, mut y) = (kp.x + x0 as f32, kp.y + y0 as f32);
            if let Some(g) = &self.sensor {
                // A sensor pixel: where it is in the rectified image (a corner
                // the rectified image does not show is of no use).
                (x, y) = g.rectify_pixel(x, y);
                if !(x >= 0.0 && y >= 0.0 && x < wf && y < hf) {
                    continue;
                }
            }
            out_kps[m] = Keypoint { x, y, response: kp.response, octave: kp.octave };
            out_desc[m].copy_from_slice(&bytes[i * 32..i * 32 + 32]);
            m += 1;
        }
        Ok(m)
    }

    /// Keep the strongest candidates, but at most a fair share per grid cell
    /// first, so texture-rich corners do not take all the features; the kept
    /// ones end up at the front of `candidates` in pick order, the rest go.
    fn spread(&mut self, width: u32, height: u32, cap: usize) -> Result<()> {
        // SAFETY: layout checked in `new`; candidates is not changed while `cands` lives.
        let cands = unsafe { keypoints_in_place(&self.candidates) };
        let n = cands.len();
        self.order.clear();
        self.order.extend(0..n as u32);
        self.order.sort_unstable_by(|&a, &b| {
            cands[b as usize].response.partial_cmp(&cands[a as usize].response).unwrap_or(std::cmp::Ordering::Equal)
        });
        let (gc, gr) = (self.cfg.grid_cols.max(1), self.cfg.grid_rows.max(1));
        let quota = cap.div_ceil(gc * gr).max(1) as u16;
        self.cell_count.iter_mut().for_each(|c| *c = 0);
        self.taken.clear();
        self.taken.resize(n, false);
        // Picked candidates, strongest first (later stages take the first ones when they thin out).
        self.chosen.clear();
        for &i in &self.order {
            if self.chosen.len() >= cap {
                break;
            }
            let kp = &cands[i as usize];
            let cx = ((kp.x / width as f32) * gc as f32).clamp(0.0, (gc - 1) as f32) as usize;
            let cy = ((kp.y / height as f32) * gr as f32).clamp(0.0, (gr - 1) as f32) as usize;
            let cell = &mut self.cell_count[cy * gc + cx];
            if *cell < quota {
                *cell += 1;
                self.taken[i as usize] = true;
                self.chosen.push(i);
            }
        }
        // Cells without texture leave room: fill it with the best of the rest.
        for &i in &self.order {
            if self.chosen.len() >= cap {
                break;
            }
            if !self.taken[i as usize] {
                self.taken[i as usize] = true;
                self.chosen.push(i);
            }
        }
        // The picks to the front, in pick order, by swaps inside the C++
        // vector (no allocation); `pos`/`at` track where each one went. Then
        // drop the tail.
        self.pos.clear();
        self.pos.extend(0..n as u32);
        self.at.clear();
        self.at.extend(0..n as u32);
        for k in 0..self.chosen.len() {
            let i = self.chosen[k] as usize;
            let p = self.pos[i] as usize;
            if p != k {
                self.candidates.swap(k, p)?;
                let displaced = self.at[k] as usize;
                self.pos[displaced] = p as u32;
                self.at[p] = displaced as u32;
                self.at[k] = i as u32;
                self.pos[i] = k as u32;
            }
        }
        while self.candidates.len() > self.chosen.len() {
            self.candidates.remove(self.candidates.len() - 1)?;
        }
        Ok(())
    }
}

/// The common part of two optional boxes (x0, y0, x1, y1); None = everywhere.
pub fn intersect(a: Option<[u32; 4]>, b: Option<[u32; 4]>) -> Option<[u32; 4]> {
    match (a, b) {
        (Some(a), Some(b)) => {
            let c = [a[0].max(b[0]), a[1].max(b[1]), a[2].min(b[2]), a[3].min(b[3])];
            // Disjoint: an empty box (nothing to search), not "everywhere".
            Some(if c[2] > c[0] && c[3] > c[1] { c } else { [c[0], c[1], c[0], c[1]] })
        }
        (a, None) => a,
        (None, b) => b,
    }
}
