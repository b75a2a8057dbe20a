//! `ssp eval` (being written).
