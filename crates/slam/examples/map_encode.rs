//! Re-encodes a saved map file (any readable version) with another float descriptor encoding
//! and reports what it costs: file sizes, and the error of the re-encoded descriptors against
//! the input's, reloaded from the written file (L2 error ‖x̂ − x‖ per descriptor, and the
//! change of the L2 distance between descriptor pairs, which is what the matcher sees).
//!
//! `cargo run -p ssp-slam --example map_encode -- IN.sspmap OUT.sspmap [f32|f16|q8]`

use ssp_slam::map::Map;
use ssp_slam::map_io::{self, DescriptorEncoding};
use ssp_slam::{Descriptor, Descriptors, SlamError};
use std::path::PathBuf;

/// Every float descriptor of `map`: the keyframes' rows, then the points'.
fn float_descriptors(map: &Map) -> Vec<Vec<f32>> {
    let mut out = Vec::new();
    for kf in map.keyframes() {
        if let Descriptors::Float { dim, data } = &kf.features.descriptors {
            out.extend(data.chunks_exact(*dim).map(<[f32]>::to_vec));
        }
    }
    for mp in map.map_points() {
        if let Descriptor::Float(v) = &mp.descriptor {
            out.push(v.clone());
        }
    }
    out
}

fn l2(a: &[f32], b: &[f32]) -> f64 {
    f64::from(ssp_features::types::distance::l2_squared(a, b)).sqrt()
}

/// `mean, p99, max` of `v`.
fn summary(mut v: Vec<f64>) -> String {
    if v.is_empty() {
        return "none".into();
    }
    v.sort_by(f64::total_cmp);
    let mean = v.iter().sum::<f64>() / v.len() as f64;
    let p99 = v[(v.len() - 1) * 99 / 100];
    format!("mean {mean:.2e}, p99 {p99:.2e}, max {:.2e}", v[v.len() - 1])
}

fn main() -> Result<(), SlamError> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let usage = || SlamError::BadInput("usage: map_encode IN OUT [f32|f16|q8]".into());
    let input = PathBuf::from(args.first().ok_or_else(usage)?);
    let output = PathBuf::from(args.get(1).ok_or_else(usage)?);
    let encoding: DescriptorEncoding = match args.get(2) {
        Some(e) => e.parse()?,
        None => DescriptorEncoding::default(),
    };
    let read = |p: &PathBuf| {
        std::fs::read(p)
            .map_err(|e| SlamError::BadInput(format!("map file {}: cannot read: {e}", p.display())))
    };
    let in_bytes = read(&input)?;
    let in_format = map_io::file_format(&in_bytes, &input.display().to_string())?;
    let (header, map) = map_io::from_bytes(&in_bytes, &input.display().to_string())?;
    map_io::save_with(&output, &map, &header, encoding)?;
    let out_bytes = read(&output)?;
    let out_format = map_io::file_format(&out_bytes, &output.display().to_string())?;
    let (_, back) = map_io::from_bytes(&out_bytes, &output.display().to_string())?;

    let (a, b) = (float_descriptors(&map), float_descriptors(&back));
    let errors: Vec<f64> = a.iter().zip(&b).map(|(x, y)| l2(x, y)).collect();
    let distance_errors: Vec<f64> = (0..a.len())
        .map(|i| {
            let j = (i * 7919 + 1) % a.len();
            (l2(&a[i], &a[j]) - l2(&b[i], &b[j])).abs()
        })
        .collect();
    let max_abs: Vec<f64> = a
        .iter()
        .map(|x| x.iter().fold(0.0_f64, |m, v| m.max(f64::from(v.abs()))))
        .collect();
    println!(
        "{}: version {}, {} descriptors, {} bytes; {} keyframes, {} points, {} × {} descriptors",
        input.display(),
        in_format.version,
        in_format.encoding,
        in_bytes.len(),
        map.num_keyframes(),
        map.num_map_points(),
        header.descriptor_dim,
        a.len()
    );
    println!(
        "{}: version {}, {} descriptors (unit: {}), {} bytes = {:.3} × the input",
        output.display(),
        out_format.version,
        out_format.encoding,
        out_format.unit_descriptors,
        out_bytes.len(),
        out_bytes.len() as f64 / in_bytes.len() as f64
    );
    println!("max |x_i| per descriptor: {}", summary(max_abs));
    println!("L2 error ‖x̂ − x‖: {}", summary(errors));
    println!("pair distance error: {}", summary(distance_errors));
    Ok(())
}
