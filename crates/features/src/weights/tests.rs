//! Unit tests of [`super`].

use super::*;

#[test]
fn parameter_counts() {
    let n = |a: Arch, c| {
        a.parameters(c)
            .iter()
            .map(|(_, s)| s.iter().product::<usize>())
            .sum::<usize>()
    };
    // The number Magic Leap quotes for superpoint_v1 (and the GGUF listing's total).
    assert_eq!(n(Arch::SpV1, 0), 1_300_865);
    assert!(n(Arch::Ssp, 11) > n(Arch::Sp, 0));
}

#[test]
fn state_dict_names() {
    assert_eq!(
        map_state_dict_name("inc.conv.conv.0.weight"),
        "enc1.conv1.weight"
    );
    assert_eq!(
        map_state_dict_name("module.down3.mpconv.1.conv.4.running_var"),
        "enc4.bn2.running_var"
    );
    assert_eq!(map_state_dict_name("convPa.bias"), "convPa.bias");
}

#[test]
fn gguf_import_round_trips_through_safetensors() {
    let Some(p) = ssp_testdata::shared("weights/superpoint_v1/superpoint.gguf") else {
        return;
    };
    let w = import_gguf(&p).unwrap();
    assert_eq!(w.num_values(), 1_300_865);
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("sp.safetensors");
    write_safetensors(&out, &w).unwrap();
    let back = read_safetensors(&out, None).unwrap();
    assert_eq!(back, w);
    let meta = read_safetensors_metadata(&out).unwrap();
    assert_eq!(meta.get("arch").map(String::as_str), Some("sp-v1"));
    // Wrong architecture: clear error.
    let e = read_safetensors(&out, Some(Arch::Sp))
        .unwrap_err()
        .to_string();
    assert!(e.contains("sp-v1") && e.contains("sp"), "{e}");
    // Truncated file: clear error naming the file.
    let bytes = std::fs::read(&out).unwrap();
    let cut = dir.path().join("cut.safetensors");
    std::fs::write(&cut, &bytes[..bytes.len() - 1000]).unwrap();
    let e = read_safetensors(&cut, None).unwrap_err().to_string();
    assert!(e.contains("cut.safetensors"), "{e}");
    // A tensor of the wrong shape: both shapes named.
    let mut bad = w.clone();
    bad.tensors[2].shape = vec![64, 32, 3, 3];
    bad.tensors[2].data.truncate(64 * 32 * 9);
    let badp = dir.path().join("bad.safetensors");
    write_safetensors(&badp, &bad).unwrap();
    let e = read_safetensors(&badp, None).unwrap_err().to_string();
    assert!(
        e.contains("conv1b.weight") && e.contains("[64, 32, 3, 3]") && e.contains("[64, 64, 3, 3]"),
        "{e}"
    );
}
