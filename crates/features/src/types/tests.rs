//! Unit tests of [`super`].

use super::*;

#[test]
fn rgb_to_grey_uses_bt601_weights() {
    let img = GrayImage::from_rgb8(2, 1, &[255, 0, 0, 10, 20, 30]).unwrap();
    assert!((img.data()[0] - 0.299).abs() < 1e-6);
    let expect = (0.299 * 10.0 + 0.587 * 20.0 + 0.114 * 30.0) / 255.0;
    assert!((img.data()[1] - expect).abs() < 1e-6);
}

#[test]
fn buffer_size_is_checked() {
    assert!(matches!(
        GrayImage::new(3, 3, vec![0.0; 8]),
        Err(FeatureError::ImageBufferSize { len: 8, .. })
    ));
}

#[test]
fn descriptor_distances() {
    let a = Descriptor::Float(vec![1.0, 0.0]);
    let b = Descriptor::Float(vec![0.0, 1.0]);
    assert!((a.distance_to(&b).unwrap() - 2f32.sqrt()).abs() < 1e-6);
    let c = Descriptor::Binary(vec![0b1011, 0xFF]);
    let d = Descriptor::Binary(vec![0b0001, 0x0F]);
    assert_eq!(c.distance_to(&d), Some(6.0));
    assert_eq!(a.distance_to(&c), None);
}

#[test]
fn descriptor_rows_view() {
    let d = Descriptors::Float {
        dim: 3,
        data: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.0],
    };
    let r = d.rows();
    assert_eq!((r.len(), r.dim(), r.kind()), (2, 3, DescriptorKind::Float));
    assert!(!r.is_binary() && !d.is_binary());
    assert_eq!(r.row(1), Some(DescriptorRef::Float(&[4.0, 5.0, 6.0])));
    assert_eq!(r.row(2), None);
    assert_eq!(DescriptorRows::from(&d), r);
    let b = DescriptorRows::binary(2, &[1, 2, 3, 4, 5, 6]).unwrap();
    assert_eq!((b.len(), b.is_binary()), (3, true));
    assert_eq!(b.row(2), Some(DescriptorRef::Binary(&[5, 6])));
    let e = DescriptorRows::float(4, &[0.0; 7]).unwrap_err().to_string();
    assert!(e.contains('7') && e.contains('4'), "{e}");
    assert!(DescriptorRows::binary(0, &[]).is_err());
    // A trailing partial row is not counted (Descriptors built by hand).
    let partial = Descriptors::Binary {
        bytes: 4,
        data: vec![0; 9],
    };
    assert_eq!(partial.len(), 2);
}

#[test]
fn unreadable_image_is_a_clear_error() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("bad.png");
    std::fs::write(&p, b"not a png").unwrap();
    let e = GrayImage::load(&p).unwrap_err().to_string();
    assert!(e.contains("bad.png") && e.contains("decode"), "{e}");
    let e = GrayImage::load(&dir.path().join("missing.png"))
        .unwrap_err()
        .to_string();
    assert!(e.contains("missing.png"), "{e}");
}
