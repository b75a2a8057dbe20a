//! Small files written by hand, for the tests of readers whose real files are not in the
//! shared data.

use std::io::Write;

/// A PyTorch state dict as `torch.save` writes it (a zip archive of a protocol-2 pickle and
/// one storage), holding `{"conv1a.weight": arange(6).view(2, 3).t()}`: a transposed (strided)
/// float tensor of shape (3, 2). The pickle is written out opcode by opcode.
pub fn torch_state_dict() -> Vec<u8> {
    let mut p: Vec<u8> = vec![0x80, 2];
    p.extend(b"ccollections\nOrderedDict\nq\x00)R");
    let key = b"conv1a.weight";
    p.push(b'X');
    p.extend((key.len() as u32).to_le_bytes());
    p.extend(key);
    // _rebuild_tensor_v2((pid), 0, (3, 2), (1, 3), False, OrderedDict())
    p.extend(b"ctorch._utils\n_rebuild_tensor_v2\n(");
    p.extend(
        b"(X\x07\x00\x00\x00storagectorch\nFloatStorage\nX\x01\x00\x00\x000X\x03\x00\x00\x00cpuK\x06tQ",
    );
    p.extend(b"K\x00K\x03K\x02\x86K\x01K\x03\x86\x89ccollections\nOrderedDict\n)RtR");
    p.push(b's');
    p.push(b'.');
    let mut z = zip::ZipWriter::new(std::io::Cursor::new(Vec::new()));
    let opts =
        zip::write::FileOptions::default().compression_method(zip::CompressionMethod::Stored);
    let mut write = || -> zip::result::ZipResult<Vec<u8>> {
        z.start_file("archive/data.pkl", opts)?;
        z.write_all(&p)?;
        z.start_file("archive/data/0", opts)?;
        for v in 0..6 {
            z.write_all(&(v as f32).to_le_bytes())?;
        }
        Ok(z.finish()?.into_inner())
    };
    write().expect("an in-memory zip archive cannot fail")
}
