//! The Rerun recorder (`rerun` cargo feature): [`crate::viz::Visualizer`] on a Rerun
//! `RecordingStream` (SDK pinned to 0.36.3; the matching viewer is `pip install
//! rerun-sdk==0.36.3`).
//!
//! Entity layout (timelines `frame` = input frame index and `time` = sequence seconds):
//! - `world` (static): view coordinates RDF (x right, y down, z forward: KITTI's camera axes);
//! - `world/camera`: the estimated `T_w_c` as a transform (rotation as a 3×3 matrix, columns
//!   = the camera axes in the world); `world/camera/image`: the pinhole model (so the viewer
//!   draws the frustum), the left image (JPEG), `…/keypoints` (tracked = green, untracked =
//!   red, or the semantic class colour when the keypoints carry one) and `…/matches` (segments
//!   from a keypoint to its map point's keypoint in the last keyframe);
//! - `world/trajectory/estimated` (orange) and `world/trajectory/ground_truth` (blue, static,
//!   relative to the first frame) with `…/ground_truth_camera` (the true position at the frame),
//!   `world/trajectory/final` (the estimate after the last
//!   keyframe corrections, at the last frame);
//! - `world/map/points` (coloured by semantic class if known, the majority class of its
//!   observations, else by depth in the reference keyframe on a blue→red ramp over
//!   [`DEPTH_NEAR_M`, `DEPTH_FAR_M`]; with class ids, named by the class legend, an annotation
//!   context logged at `world`), `world/map/keyframes`
//!   (centres), `world/map/covisibility`, `world/map/loops`;
//! - `timings/<component>` (ms) and `map/keyframes`, `map/points` as scalar plots.
//!
//! A blueprint sent with the recording lays the viewer out (3-D world left; image, timings and
//! map-size plots right) and makes it follow the latest frame. Checked: `rerun rrd verify`
//! passes on `ssp run --rerun` and `ssp view` recordings (`crates/cli/tests/rerun_cli.rs`), and
//! a viewer screenshot is in `docs/rerun-demo.png` (docs/RESULTS.md, "Rerun recording").
//! **Partial**: covisibility and loop edges are logged only when a keyframe is made and at the
//! end (not animated per frame), and the keypoints are coloured by class only when the
//! extractor reports classes.

#![allow(non_snake_case)]

use crate::viz::{FrameRecord, MapSnapshot, Target, Visualizer};
use anyhow::{Context, Result};
use rerun::blueprint::components::{PanelState, PlayState};
use rerun::blueprint::{
    Blueprint, BlueprintActivation, BlueprintPanel, Horizontal, SelectionPanel, Spatial2DView,
    Spatial3DView, TimePanel, TimeSeriesView, Vertical,
};
use rerun::{
    Color, EncodedImage, LineStrips2D, LineStrips3D, Pinhole, Points2D, Points3D, RecordingStream,
    RecordingStreamBuilder, Scalars, TextLog, Transform3D, ViewCoordinates,
};
use ssp_geometry::{Se3, StereoRig};

/// Application id of the recordings.
const APP_ID: &str = "ssp-slam";
/// JPEG quality of the logged images (small files, artefacts invisible at viewer scale).
const JPEG_QUALITY: u8 = 80;
/// Near end of the depth colour ramp (metres).
pub const DEPTH_NEAR_M: f32 = 2.0;
/// Far end of the depth colour ramp (metres; ORB-SLAM2's far threshold on KITTI is 35 b ≈ 19 m).
pub const DEPTH_FAR_M: f32 = 40.0;
/// Keypoint marker radius (pixels).
const KEYPOINT_RADIUS: f32 = 2.0;
/// Map point radius (metres).
const MAP_POINT_RADIUS: f32 = 0.08;
/// Line width of the estimated trajectories (metres).
const TRAJECTORY_RADIUS: f32 = 0.1;
/// Line width of the ground truth, wider so that it shows under an accurate estimate (metres).
const GROUND_TRUTH_RADIUS: f32 = 0.25;
/// Line width of the matches in the image (pixels).
const MATCH_RADIUS: f32 = 0.5;
/// Distance of the image plane in the 3-D view (metres; only the frustum's drawn size).
const FRUSTUM_DEPTH_M: f32 = 2.0;
const TRACKED: [u8; 3] = [40, 220, 60];
const UNTRACKED: [u8; 3] = [230, 50, 40];
const MATCH: [u8; 3] = [250, 210, 40];
const ESTIMATE: [u8; 3] = [255, 140, 0];
const FINAL_ESTIMATE: [u8; 3] = [255, 60, 0];
const GROUND_TRUTH: [u8; 3] = [30, 120, 255];
const KEYFRAME: [u8; 3] = [200, 60, 220];
const COVISIBILITY: [u8; 4] = [120, 200, 120, 110];
const LOOP: [u8; 3] = [255, 0, 160];

/// The semantic class colour ([`ssp_app::semantic::class_colour`]: the SegNet CamVid palette
/// of the renderer's label previews; void and classes beyond it black).
fn class_colour(c: u16) -> Color {
    rgb(ssp_app::semantic::class_colour(c))
}

fn rgb([r, g, b]: [u8; 3]) -> Color {
    Color::from_rgb(r, g, b)
}

/// Blue (near) → red (far) ramp.
fn depth_colour(z: f32) -> Color {
    let u = if z.is_finite() {
        ((z - DEPTH_NEAR_M) / (DEPTH_FAR_M - DEPTH_NEAR_M)).clamp(0.0, 1.0)
    } else {
        1.0
    };
    let r = (255.0 * u) as u8;
    let b = (255.0 * (1.0 - u)) as u8;
    let g = (255.0 * (1.0 - (2.0 * u - 1.0).abs())) as u8;
    Color::from_rgb(r, g, b)
}

fn p3(T: &Se3) -> [f32; 3] {
    let t = T.translation;
    [t.x as f32, t.y as f32, t.z as f32]
}

fn transform(T_w_c: &Se3) -> Transform3D {
    let r = &T_w_c.rotation;
    // Columns of R (rerun's Mat3x3 is column-major).
    let cols = [
        [r[(0, 0)] as f32, r[(1, 0)] as f32, r[(2, 0)] as f32],
        [r[(0, 1)] as f32, r[(1, 1)] as f32, r[(2, 1)] as f32],
        [r[(0, 2)] as f32, r[(1, 2)] as f32, r[(2, 2)] as f32],
    ];
    Transform3D::from_translation_mat3x3(p3(T_w_c), cols)
}

/// The viewer layout sent with the recording: the 3-D world (map, trajectories, camera) on the
/// left; the left image with keypoints and matches, the timings plot and the map-size plots on
/// the right; the time panel follows the latest frame, so a finished recording opens at its end.
fn layout() -> Blueprint {
    Blueprint::new(
        Horizontal::new([
            Spatial3DView::new("map and trajectories")
                .with_origin("world")
                .into(),
            Vertical::new([
                Spatial2DView::new("left image: keypoints, matches to the last keyframe")
                    .with_origin("world/camera/image")
                    .into(),
                TimeSeriesView::new("timings (ms)")
                    .with_origin("timings")
                    .into(),
                Horizontal::new([
                    TimeSeriesView::new("keyframes")
                        .with_origin("map/keyframes")
                        .into(),
                    TimeSeriesView::new("map points")
                        .with_origin("map/points")
                        .into(),
                ])
                .into(),
            ])
            .with_row_shares([0.4, 0.35, 0.25])
            .into(),
        ])
        .with_column_shares([0.55, 0.45]),
    )
    .with_blueprint_panel(BlueprintPanel::new().with_state(PanelState::Collapsed))
    .with_selection_panel(SelectionPanel::new().with_state(PanelState::Collapsed))
    .with_time_panel(TimePanel::new().with_play_state(PlayState::Following))
}

/// A Rerun recording stream with the ssp-slam layout.
pub struct RerunRecorder {
    rec: RecordingStream,
    target: Target,
    estimated: Vec<[f32; 3]>,
}

impl RerunRecorder {
    /// Opens a recording to a file, a running viewer, or a spawned viewer.
    pub fn open(target: &Target, name: &str) -> Result<Self> {
        let builder = RecordingStreamBuilder::new(APP_ID).recording_name(name);
        let rec = match target {
            Target::File(path) => {
                if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(dir)
                        .with_context(|| format!("cannot create {}", dir.display()))?;
                }
                builder
                    .save(path)
                    .with_context(|| format!("cannot write the recording {}", path.display()))?
            }
            Target::Connect(addr) => {
                builder.connect_grpc_opts(addr.clone()).with_context(|| {
                    format!("cannot stream to {addr} (expected rerun+http://HOST:PORT/proxy)")
                })?
            }
            Target::Spawn => builder
                .spawn()
                .context("cannot spawn the rerun viewer (is `rerun` 0.36.3 on PATH?)")?,
        };
        layout()
            .send(&rec, BlueprintActivation::default())
            .context("rerun: the viewer layout")?;
        Ok(Self {
            rec,
            target: target.clone(),
            estimated: Vec::new(),
        })
    }

    fn set_time(&self, index: usize, timestamp: Option<f64>) {
        self.rec.set_time_sequence("frame", index as i64);
        if let Some(t) = timestamp {
            self.rec
                .set_time("time", std::time::Duration::from_secs_f64(t.max(0.0)));
        }
    }
}

impl Visualizer for RerunRecorder {
    fn setup(&mut self, rig: &StereoRig, ground_truth: Option<&[Se3]>) -> Result<()> {
        let c = &rig.left;
        self.rec
            .log_static("world", &ViewCoordinates::RDF())
            .context("rerun: world")?;
        // The class legend of the keypoints and map points (CamVid's classes, the shipped
        // models' and the renderer's).
        let classes = ssp_app::semantic::CAMVID_CLASS_NAMES
            .iter()
            .chain(std::iter::once(&"Void"))
            .enumerate()
            .map(|(i, &name)| {
                let [r, g, b] = ssp_app::semantic::class_colour(i as u16);
                (i as u16, name, rerun::Rgba32::from_rgb(r, g, b))
            });
        self.rec
            .log_static("world", &rerun::AnnotationContext::new(classes))
            .context("rerun: class legend")?;
        self.rec.log_static(
            "world/camera/image",
            &Pinhole::from_focal_length_and_resolution(
                [c.fx as f32, c.fy as f32],
                [c.width as f32, c.height as f32],
            )
            .with_principal_point([c.cx as f32, c.cy as f32])
            .with_image_plane_distance(FRUSTUM_DEPTH_M),
        )?;
        if let Some(gt) = ground_truth {
            let strip: Vec<[f32; 3]> = gt.iter().map(p3).collect();
            self.rec.log_static(
                "world/trajectory/ground_truth",
                &LineStrips3D::new([strip])
                    .with_colors([rgb(GROUND_TRUTH)])
                    .with_radii([GROUND_TRUTH_RADIUS])
                    .with_labels(["ground truth"]),
            )?;
        }
        Ok(())
    }

    fn frame(&mut self, f: &FrameRecord<'_>) -> Result<()> {
        self.set_time(f.index, Some(f.timestamp));
        if let Some(T) = &f.T_w_c {
            self.rec.log("world/camera", &transform(T))?;
            self.estimated.push(p3(T));
            if self.estimated.len() >= 2 {
                self.rec.log(
                    "world/trajectory/estimated",
                    &LineStrips3D::new([self.estimated.clone()])
                        .with_colors([rgb(ESTIMATE)])
                        .with_radii([TRAJECTORY_RADIUS])
                        .with_labels(["estimated"]),
                )?;
            }
        }
        // An empty image means "no image this frame" (`ssp view --image-stride`).
        if f.image.width() > 0 && f.image.height() > 0 {
            let mut jpeg = Vec::new();
            image::codecs::jpeg::JpegEncoder::new_with_quality(&mut jpeg, JPEG_QUALITY)
                .encode_image(f.image)
                .context("rerun: JPEG encoding of the left image")?;
            self.rec.log(
                "world/camera/image",
                &EncodedImage::from_file_contents(jpeg),
            )?;
        }
        let positions: Vec<[f32; 2]> = f.keypoints.iter().map(|k| [k.x, k.y]).collect();
        let colours: Vec<Color> = f
            .keypoints
            .iter()
            .enumerate()
            .map(|(i, k)| match (k.class, f.tracked) {
                (Some(c), _) => class_colour(c),
                (None, Some(t)) if t.get(i).copied().unwrap_or(false) => rgb(TRACKED),
                (None, Some(_)) => rgb(UNTRACKED),
                (None, None) => rgb(TRACKED),
            })
            .collect();
        self.rec.log(
            "world/camera/image/keypoints",
            &Points2D::new(positions)
                .with_colors(colours)
                .with_radii([KEYPOINT_RADIUS]),
        )?;
        let strips: Vec<Vec<[f32; 2]>> = f.matches.iter().map(|(a, b)| vec![*a, *b]).collect();
        self.rec.log(
            "world/camera/image/matches",
            &LineStrips2D::new(strips)
                .with_colors([rgb(MATCH)])
                .with_radii([MATCH_RADIUS]),
        )?;
        if let Some(T) = &f.gt_T_w_c {
            self.rec.log(
                "world/trajectory/ground_truth_camera",
                &Points3D::new([p3(T)])
                    .with_colors([rgb(GROUND_TRUTH)])
                    .with_radii([GROUND_TRUTH_RADIUS]),
            )?;
        }
        let t = &f.timing;
        for (name, v) in [
            ("extraction", t.extraction_ms),
            ("stereo", t.stereo_ms),
            ("tracking", t.tracking_ms),
            ("local_map", t.local_map_ms),
            ("local_ba", t.local_ba_ms),
        ] {
            self.rec
                .log(format!("timings/{name}"), &Scalars::single(v))?;
        }
        self.rec
            .log("map/keyframes", &Scalars::single(f.keyframes as f64))?;
        self.rec
            .log("map/points", &Scalars::single(f.map_points as f64))?;
        if f.state != "Ok" {
            self.rec.log(
                "log",
                &TextLog::new(format!("frame {}: {}", f.index, f.state)),
            )?;
        }
        Ok(())
    }

    fn map(&mut self, index: usize, m: &MapSnapshot) -> Result<()> {
        self.set_time(index, None);
        let colours: Vec<Color> = m
            .classes
            .iter()
            .zip(&m.depths)
            .map(|(c, &z)| match c {
                Some(c) => class_colour(*c),
                None => depth_colour(z),
            })
            .collect();
        let mut points = Points3D::new(m.points.clone())
            .with_colors(colours)
            .with_radii([MAP_POINT_RADIUS]);
        if m.classes.iter().any(Option::is_some) {
            // Class ids name each point's class in the viewer (the legend logged at `world`);
            // a point without one is shown as void.
            points = points.with_class_ids(
                m.classes
                    .iter()
                    .map(|c| c.unwrap_or(ssp_app::semantic::CAMVID_VOID)),
            );
        }
        self.rec.log("world/map/points", &points)?;
        let centres: Vec<[f32; 3]> = m.keyframes.iter().map(p3).collect();
        self.rec.log(
            "world/map/keyframes",
            &Points3D::new(centres.clone())
                .with_colors([rgb(KEYFRAME)])
                .with_radii([2.0 * MAP_POINT_RADIUS]),
        )?;
        let edges = |e: &[(usize, usize)]| -> Vec<Vec<[f32; 3]>> {
            e.iter()
                .filter(|(a, b)| *a < centres.len() && *b < centres.len())
                .map(|&(a, b)| vec![centres[a], centres[b]])
                .collect()
        };
        self.rec.log(
            "world/map/covisibility",
            &LineStrips3D::new(edges(&m.covisibility)).with_colors([
                Color::from_unmultiplied_rgba(
                    COVISIBILITY[0],
                    COVISIBILITY[1],
                    COVISIBILITY[2],
                    COVISIBILITY[3],
                ),
            ]),
        )?;
        self.rec.log(
            "world/map/loops",
            &LineStrips3D::new(edges(&m.loops))
                .with_colors([rgb(LOOP)])
                .with_radii([TRAJECTORY_RADIUS]),
        )?;
        Ok(())
    }

    fn trajectory(&mut self, index: usize, T_w_c: &[Se3]) -> Result<()> {
        self.set_time(index, None);
        let strip: Vec<[f32; 3]> = T_w_c.iter().map(p3).collect();
        self.rec.log(
            "world/trajectory/final",
            &LineStrips3D::new([strip])
                .with_colors([rgb(FINAL_ESTIMATE)])
                .with_radii([TRAJECTORY_RADIUS])
                .with_labels(["estimated (final)"]),
        )?;
        Ok(())
    }

    fn finish(&mut self) -> Result<()> {
        self.rec
            .flush_blocking()
            .with_context(|| format!("rerun: flushing the recording ({:?})", self.target))?;
        self.rec.disconnect();
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_ramp_ends() {
        let near = depth_colour(0.0).to_array();
        let far = depth_colour(100.0).to_array();
        assert_eq!((near[0], near[2]), (0, 255));
        assert_eq!((far[0], far[2]), (255, 0));
    }
}
