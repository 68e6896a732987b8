//! The reference keyframe `tiltcam eval` measures a dataset against: the
//! dataset's own (reference.yaml's image and plane pose), or one taught
//! elsewhere and given as a keyframe file (`tiltcam reference`'s
//! reference.tkf, `--reference`), checked as the appliance checks `[reference]
//! file`. The truth is the dataset's either way.

use super::eval_error::EvalError;
use crate::dataset::{Dataset, REFERENCE_FILE};
use crate::measure::chain::VisionConfig;
use crate::measure::reference::dataset_reference;
use crate::reference::file::read_keyframe;
use crate::reference::ReferenceKeyframe;
use std::path::Path;

/// The keyframe to measure `ds` against, and what it is (for the report).
pub fn eval_reference(
    ds: &Dataset,
    vision: &VisionConfig,
    keyframe_file: Option<&Path>,
) -> Result<(ReferenceKeyframe, String), EvalError> {
    let Some(path) = keyframe_file else {
        return Ok((dataset_reference(ds, vision)?, format!("{REFERENCE_FILE} (the dataset's plane pose)")));
    };
    let named = path.display().to_string();
    let kff = read_keyframe(path)
        .map_err(|e| EvalError::Reference { what: "the keyframe file".to_string(), source: Box::new(e) })?;
    kff.check_camera(&ds.camera, &named).map_err(|e| EvalError::Reference {
        what: format!("{named} against the dataset's {}", crate::dataset::CAMERA_FILE),
        source: Box::new(e),
    })?;
    for d in kff.orb.differences(&vision.orb.settings()) {
        eprintln!("tiltcam eval: warning: {named}: made with other ORB settings ({d}); teach it again with `tiltcam reference --config` and this rt-config");
    }
    Ok((kff.keyframe, named))
}
