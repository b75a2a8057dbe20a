//! Typed ids of keyframes and map points: indices into the arenas of a [`crate::Map`], kept
//! apart from the map so that the error type can name them without depending on it.

use serde::{Deserialize, Serialize};

/// Id of a keyframe in a [`crate::Map`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct KeyFrameId(pub u32);

/// Id of a map point in a [`crate::Map`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord, Serialize, Deserialize)]
pub struct MapPointId(pub u32);
