//! Opens the recording sink of a [`Target`]: the Rerun recorder with the `rerun` feature, else
//! a clear error. (Its own module so that the sink's types in `viz` and the recorder in
//! `rerun_log` import in one direction only.)

use anyhow::Result;

use crate::viz::{Target, Visualizer};

/// Opens a sink.
#[cfg(feature = "rerun")]
pub fn open(target: &Target, name: &str) -> Result<Box<dyn Visualizer>> {
    Ok(Box::new(crate::rerun_log::RerunRecorder::open(
        target, name,
    )?))
}

/// Without the `rerun` feature there is no sink: a clear error.
#[cfg(not(feature = "rerun"))]
pub fn open(target: &Target, _name: &str) -> Result<Box<dyn Visualizer>> {
    anyhow::bail!(
        "{target:?}: this ssp was built without the `rerun` feature; rebuild with \
         `cargo build --release -p ssp-cli --features rerun` (scripts/demo.sh does)"
    )
}
