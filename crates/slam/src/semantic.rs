//! Dynamic-point rejection from the extractor's semantic classes (`[slam] semantic_filter`).
//!
//! A keypoint whose class (the semantic head's argmax at its pixel) is one of the movable
//! classes (CamVid's car, pedestrian and bicyclist by default) is removed from the frame before
//! anything else sees it: it is not matched in tracking, so it never weighs on the pose, and it
//! never becomes a map point (stereo initialisation, new keyframe points, local-mapping
//! triangulation all start from the frame's keypoints). This is the a-priori rule of DynaSLAM
//! (Bescos et al., RA-L 2018: features on "potentially dynamic" classes are dropped, moving or
//! not).
//!
//! **Parked cars** are the hard case: they are static and often carry many well-textured
//! points, and the rule drops them too, as DynaSLAM's a-priori mask does. What that costs on
//! static sequences is measured (docs/RESULTS.md, "The semantic head at work"). A finer rule
//! (keep car points whose reprojection stays consistent over several keyframes) is not built.
//!
//! A keypoint without a class (an extractor without a semantic head) is kept.

use ssp_features::Features;

/// Which keypoints a frame keeps.
#[derive(Debug, Clone, PartialEq, Eq, Default)]
pub enum SemanticFilter {
    /// Every keypoint.
    #[default]
    Off,
    /// Not those of these classes (ids of the extractor's semantic head).
    Dynamic {
        /// Movable class ids.
        classes: Vec<u16>,
    },
}

impl SemanticFilter {
    /// Whether a keypoint of class `class` is dropped.
    pub fn drops(&self, class: Option<u16>) -> bool {
        match (self, class) {
            (Self::Dynamic { classes }, Some(c)) => classes.contains(&c),
            _ => false,
        }
    }

    /// `features` without the dropped keypoints (and their descriptors), and how many were
    /// dropped. The order of the kept keypoints is unchanged.
    pub fn apply(&self, mut features: Features) -> (Features, usize) {
        if matches!(self, Self::Off) {
            return (features, 0);
        }
        let keep: Vec<usize> = features
            .keypoints
            .iter()
            .enumerate()
            .filter(|(_, k)| !self.drops(k.class))
            .map(|(i, _)| i)
            .collect();
        let dropped = features.keypoints.len() - keep.len();
        if dropped == 0 {
            return (features, 0);
        }
        features.descriptors = features.descriptors.select(&keep);
        features.keypoints = keep.iter().map(|&i| features.keypoints[i]).collect();
        (features, dropped)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ssp_features::{Descriptors, Keypoint};

    fn kp(x: f32, class: Option<u16>) -> Keypoint {
        Keypoint {
            x,
            y: 1.0,
            score: 1.0,
            octave: 0,
            class,
        }
    }

    #[test]
    fn exactly_the_listed_classes_are_dropped() {
        let classes = [Some(3), Some(8), None, Some(9), Some(10), Some(8), Some(1)];
        let f = Features {
            width: 10,
            height: 10,
            keypoints: classes
                .iter()
                .enumerate()
                .map(|(i, &c)| kp(i as f32, c))
                .collect(),
            descriptors: Descriptors::Float {
                dim: 2,
                data: (0..14).map(|v| v as f32).collect(),
            },
            labels: None,
        };
        let filter = SemanticFilter::Dynamic {
            classes: vec![8, 9, 10],
        };
        let (kept, dropped) = filter.apply(f.clone());
        assert_eq!(dropped, 4);
        let xs: Vec<f32> = kept.keypoints.iter().map(|k| k.x).collect();
        assert_eq!(xs, vec![0.0, 2.0, 6.0]);
        assert_eq!(
            kept.descriptors,
            Descriptors::Float {
                dim: 2,
                data: vec![0.0, 1.0, 4.0, 5.0, 12.0, 13.0]
            }
        );
        let (same, none) = SemanticFilter::Off.apply(f.clone());
        assert_eq!((same, none), (f, 0));
    }
}
