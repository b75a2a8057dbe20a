//! ORB-SLAM2 settings files (OpenCV `FileStorage` YAML dialect, `%YAML:1.0`).
//!
//! Only the flat `Key.sub: value` scalars are read (that is where ORB-SLAM2 keeps the camera,
//! the ORB extractor and the viewer parameters); `!!opencv-matrix` blocks and other nested maps
//! are skipped. The camera block becomes a [`CameraSettings`]: pinhole intrinsics, distortion,
//! size, fps, `bf` = baseline · fx (stereo), the close/far depth threshold `ThDepth` (in
//! baselines) and the extractor parameters when present.

use crate::{DatasetError, Result};
use serde::{Deserialize, Serialize};
use ssp_geometry::{PinholeCamera, StereoRig};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// The camera and extractor parameters of an ORB-SLAM2 settings file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CameraSettings {
    /// Focal length x.
    pub fx: f64,
    /// Focal length y.
    pub fy: f64,
    /// Principal point x.
    pub cx: f64,
    /// Principal point y.
    pub cy: f64,
    /// Radial/tangential distortion (k1, k2, p1, p2); zero for rectified KITTI.
    pub distortion: [f64; 4],
    /// Image width (0 if the file does not say).
    pub width: u32,
    /// Image height (0 if the file does not say).
    pub height: u32,
    /// Frame rate.
    pub fps: f64,
    /// Stereo baseline times fx (`Camera.bf`), if stereo.
    pub bf: Option<f64>,
    /// Close/far threshold in baselines (`ThDepth`).
    pub th_depth: Option<f64>,
    /// Colour order (`Camera.RGB`: 1 = RGB, 0 = BGR).
    pub rgb: Option<bool>,
    /// Number of features (`ORBextractor.nFeatures` or `FeatureTrackerConfig.nFeatures`).
    pub n_features: Option<u32>,
    /// Pyramid scale factor (`ORBextractor.scaleFactor`).
    pub scale_factor: Option<f64>,
    /// Pyramid levels (`ORBextractor.nLevels`).
    pub n_levels: Option<u32>,
}

impl CameraSettings {
    /// The pinhole camera.
    pub fn camera(&self) -> Result<PinholeCamera> {
        Ok(PinholeCamera::new(
            self.fx,
            self.fy,
            self.cx,
            self.cy,
            self.width,
            self.height,
        )?)
    }

    /// The stereo rig, if the file has `Camera.bf`.
    pub fn stereo_rig(&self) -> Result<Option<StereoRig>> {
        match self.bf {
            Some(bf) => Ok(Some(StereoRig::new(self.camera()?, bf / self.fx)?)),
            None => Ok(None),
        }
    }
}

/// The flat scalar entries of an OpenCV YAML file, with their line numbers.
#[derive(Debug, Clone, Default)]
pub struct OpenCvYaml {
    path: PathBuf,
    entries: BTreeMap<String, (String, usize)>,
}

impl OpenCvYaml {
    /// Reads a file.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| DatasetError::io(path, e))?;
        Self::parse(path, &text)
    }

    /// Parses text (the path is used in error messages).
    pub fn parse(path: &Path, text: &str) -> Result<Self> {
        let mut entries = BTreeMap::new();
        let mut in_block = false;
        for (i, raw) in text.lines().enumerate() {
            let line_no = i + 1;
            let line = strip_comment(raw);
            if line.trim().is_empty() || line.starts_with("%YAML") || line.trim() == "---" {
                continue;
            }
            let indented = line.starts_with(' ') || line.starts_with('\t');
            if indented {
                if in_block {
                    continue;
                }
                return Err(DatasetError::parse(
                    path,
                    line_no,
                    format!("unexpected indentation: {raw:?}"),
                ));
            }
            in_block = false;
            let Some((key, value)) = line.split_once(':') else {
                return Err(DatasetError::parse(
                    path,
                    line_no,
                    format!("expected `key: value`, got {raw:?}"),
                ));
            };
            let key = key.trim().to_string();
            let value = value.trim();
            if value.is_empty()
                || value.starts_with("!!")
                || value.starts_with('{')
                || value.starts_with('[')
            {
                // A nested map / matrix: skip its indented lines.
                in_block = value.is_empty() || value.starts_with("!!");
                continue;
            }
            let value = value.trim_matches('"').to_string();
            entries.insert(key, (value, line_no));
        }
        Ok(Self {
            path: path.to_path_buf(),
            entries,
        })
    }

    /// A raw value.
    pub fn get(&self, key: &str) -> Option<&str> {
        self.entries.get(key).map(|(v, _)| v.as_str())
    }

    /// A number, `None` if absent; an error naming the line if it does not parse or is not finite.
    pub fn number(&self, key: &str) -> Result<Option<f64>> {
        match self.entries.get(key) {
            None => Ok(None),
            Some((v, line)) => match v.parse::<f64>() {
                Ok(x) if x.is_finite() => Ok(Some(x)),
                _ => Err(DatasetError::parse(
                    &self.path,
                    *line,
                    format!("{key}: not a finite number: {v:?}"),
                )),
            },
        }
    }

    /// A required number.
    pub fn required(&self, key: &str) -> Result<f64> {
        self.number(key)?.ok_or_else(|| {
            DatasetError::invalid(&self.path, format!("missing required key `{key}`"))
        })
    }

    /// A non-negative integer, `None` if absent.
    pub fn unsigned(&self, key: &str) -> Result<Option<u32>> {
        match self.number(key)? {
            None => Ok(None),
            Some(x) if x >= 0.0 && x.fract() == 0.0 && x <= u32::MAX as f64 => Ok(Some(x as u32)),
            Some(x) => {
                let line = self.entries.get(key).map(|(_, l)| *l).unwrap_or(0);
                Err(DatasetError::parse(
                    &self.path,
                    line,
                    format!("{key}: expected a non-negative integer, got {x}"),
                ))
            }
        }
    }
}

fn strip_comment(line: &str) -> &str {
    match line.find('#') {
        Some(i) => &line[..i],
        None => line,
    }
    .trim_end()
}

/// Reads the camera block (and extractor parameters) of an ORB-SLAM2 settings file.
pub fn read_orbslam_settings(path: &Path) -> Result<CameraSettings> {
    let y = OpenCvYaml::read(path)?;
    let fx = y.required("Camera.fx")?;
    let fy = y.required("Camera.fy")?;
    if fx <= 0.0 || fy <= 0.0 {
        return Err(DatasetError::invalid(
            path,
            format!("focal lengths must be positive (fx = {fx}, fy = {fy})"),
        ));
    }
    let bf = y.number("Camera.bf")?;
    if let Some(b) = bf {
        if b <= 0.0 {
            return Err(DatasetError::invalid(
                path,
                format!("Camera.bf must be positive, got {b}"),
            ));
        }
    }
    Ok(CameraSettings {
        fx,
        fy,
        cx: y.required("Camera.cx")?,
        cy: y.required("Camera.cy")?,
        distortion: [
            y.number("Camera.k1")?.unwrap_or(0.0),
            y.number("Camera.k2")?.unwrap_or(0.0),
            y.number("Camera.p1")?.unwrap_or(0.0),
            y.number("Camera.p2")?.unwrap_or(0.0),
        ],
        width: y.unsigned("Camera.width")?.unwrap_or(0),
        height: y.unsigned("Camera.height")?.unwrap_or(0),
        fps: y.number("Camera.fps")?.unwrap_or(10.0),
        bf,
        th_depth: y.number("ThDepth")?,
        rgb: y.number("Camera.RGB")?.map(|v| v != 0.0),
        n_features: match y.unsigned("ORBextractor.nFeatures")? {
            Some(n) => Some(n),
            None => y.unsigned("FeatureTrackerConfig.nFeatures")?,
        },
        scale_factor: y.number("ORBextractor.scaleFactor")?,
        n_levels: y.unsigned("ORBextractor.nLevels")?,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn shared(name: &str) -> Option<PathBuf> {
        ssp_testdata::shared(Path::new("kitti/settings").join(name))
    }

    #[test]
    fn reads_shared_kitti_settings() {
        let Some(p) = shared("KITTI00-02.yaml") else {
            return;
        };
        let s = read_orbslam_settings(&p).unwrap();
        assert_eq!((s.fx, s.cx, s.cy), (718.856, 607.1928, 185.2157));
        assert_eq!((s.width, s.height), (1241, 376));
        let rig = s.stereo_rig().unwrap().unwrap();
        // bf = 386.1448 = fx · b  →  b ≈ 0.5372 m (KITTI's baseline).
        assert!((rig.baseline - 0.537165).abs() < 1e-5, "{}", rig.baseline);
        assert_eq!(s.th_depth, Some(35.0));
        assert_eq!(s.n_features, Some(2000));
        let Some(p) = shared("KITTI04-12.yaml") else {
            return;
        };
        let s = read_orbslam_settings(&p).unwrap();
        assert_eq!((s.fx, s.width, s.th_depth), (707.0912, 1226, Some(40.0)));
    }

    #[test]
    fn orbslam2_dialect_with_matrix_blocks() {
        let text = "%YAML:1.0\n# comment\nCamera.fx: 458.654\nCamera.fy: 457.296\nCamera.cx: 367.215\nCamera.cy: 248.375\nLEFT.K: !!opencv-matrix\n   rows: 3\n   cols: 3\n   dt: d\n   data: [1,0,0, 0,1,0, 0,0,1]\nORBextractor.nFeatures: 1200\nORBextractor.scaleFactor: 1.2\nORBextractor.nLevels: 8\n";
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("euroc.yaml");
        std::fs::write(&p, text).unwrap();
        let s = read_orbslam_settings(&p).unwrap();
        assert_eq!(s.n_features, Some(1200));
        assert_eq!(s.n_levels, Some(8));
        assert_eq!(s.scale_factor, Some(1.2));
        assert!(s.bf.is_none());
    }

    #[test]
    fn errors_name_key_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.yaml");
        std::fs::write(
            &p,
            "Camera.fx: abc\nCamera.fy: 1\nCamera.cx: 1\nCamera.cy: 1\n",
        )
        .unwrap();
        let e = read_orbslam_settings(&p).unwrap_err().to_string();
        assert!(e.contains("bad.yaml:1") && e.contains("Camera.fx"), "{e}");
        std::fs::write(&p, "Camera.fy: 1\nCamera.cx: 1\nCamera.cy: 1\n").unwrap();
        let e = read_orbslam_settings(&p).unwrap_err().to_string();
        assert!(e.contains("missing required key `Camera.fx`"), "{e}");
    }
}
