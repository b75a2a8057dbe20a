#!/usr/bin/env python3
"""PyTorch side of `ssp bench extract --python PY`: the same SuperPoint v1 network (Magic Leap's
architecture, written here from the paper's description) with the same weights, timed at the same
sizes, threads and precisions as the Rust/tch path. Prints one JSON object
{"torch": version, "rows": [...]} whose rows have the keys of the Rust rows.

Weights: Magic Leap's GGUF file (read here with numpy) or a safetensors file written by
`ssp weights import` (arch sp-v1). Images are converted to grey with 0.299 R + 0.587 G + 0.114 B,
divided by 255, and resized (bilinear) to 640x480 and 1241x376, padded to multiples of 8 by edge
replication, as the Rust side does. Post-processing is the straightforward NumPy version
(softmax, depth-to-space, threshold, greedy NMS on a grid, border, bilinear grid_sample),
timed separately. `network_cpu_ms` is the process CPU time (all threads) per network pass,
less sensitive than wall time to other processes on a shared machine. Rows `pytorch` use PyTorch's default NCHW layout, rows `pytorch-cl` the
channels-last layout (PyTorch's own fast path to oneDNN).

Precision `int8` (with `--int8-scales FILE`, the JSON of `ssp weights calibrate`): the same
quantisation as the Rust int8 executor (crates/features/src/int8.rs): uint8 activations with the
file's scales, int8 weights per output channel (max |w| / 127), oneDNN's `qconv_prepack` (with the
input shape) / `qconv_pointwise` (fused ReLU and requantisation; f32 out for the 1x1 heads) and
`quantized::max_pool2d` on plain uint8 channels-last tensors. Here the two heads stay four
convolutions (the Rust side merges them into two); one row `pytorch-cl` int8.

Run: benches/venv/bin/python benches/superpoint_torch_bench.py --weights W --threads 2
"""
import argparse
import json
import struct
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

GGUF_LAYERS = ["conv1a", "conv1b", "conv2a", "conv2b", "conv3a", "conv3b", "conv4a", "conv4b",
               "convPa", "convPb", "convDa", "convDb"]
SIZES = [(640, 480), (1241, 376)]
CELL = 8


def read_gguf(path):
    """Minimal GGUF v3 reader: F32/F16 tensors as numpy arrays (numpy shape = dims reversed)."""
    b = open(path, "rb").read()
    pos = 0

    def take(n):
        nonlocal pos
        s = b[pos:pos + n]
        pos += n
        return s

    def u32():
        return struct.unpack("<I", take(4))[0]

    def u64():
        return struct.unpack("<Q", take(8))[0]

    def string():
        return take(u64()).decode()

    sizes = {0: 1, 1: 1, 2: 2, 3: 2, 4: 4, 5: 4, 6: 4, 7: 1, 10: 8, 11: 8, 12: 8}

    def value(t):
        if t == 8:
            return string()
        if t == 9:
            et, n = u32(), u64()
            return [value(et) for _ in range(n)]
        return take(sizes[t])

    assert take(4) == b"GGUF" and u32() == 3
    nt, nkv = u64(), u64()
    meta = {}
    for _ in range(nkv):
        k = string()
        meta[k] = value(u32())
    infos = []
    for _ in range(nt):
        name = string()
        nd = u32()
        dims = [u64() for _ in range(nd)]
        infos.append((name, dims, u32(), u64()))
    align = 32
    start = (pos + align - 1) // align * align
    out = {}
    for name, dims, ty, off in infos:
        n = int(np.prod(dims))
        dt = {0: np.float32, 1: np.float16}[ty]
        a = np.frombuffer(b, dtype=dt, count=n, offset=start + off).astype(np.float32)
        out[name] = a.reshape(list(reversed(dims)))
    return out


def read_safetensors(path):
    b = open(path, "rb").read()
    n = struct.unpack("<Q", b[:8])[0]
    header = json.loads(b[8:8 + n])
    out = {}
    for k, v in header.items():
        if k == "__metadata__":
            continue
        s, e = v["data_offsets"]
        dt = {"F32": np.float32, "F16": np.float16}[v["dtype"]]
        out[k] = np.frombuffer(b[8 + n + s:8 + n + e], dtype=dt).astype(np.float32).reshape(v["shape"])
    return out


def state_dict(path):
    if path.endswith(".gguf"):
        raw = read_gguf(path)
        sd = {}
        for i, base in enumerate(GGUF_LAYERS):
            sd[base + ".weight"] = raw[f"l{i}_weights"]
            sd[base + ".bias"] = raw[f"l{i}_biases"].reshape(-1)
        return sd
    return read_safetensors(path)


class SuperPointV1(nn.Module):
    """VGG encoder 64-64-64-64-128-128-128-128 (ReLU, 2x2 max-pool after the 2nd, 4th and 6th
    conv), detector head 3x3->256, 1x1->65, descriptor head 3x3->256, 1x1->256, L2 normalised."""

    def __init__(self):
        super().__init__()
        chans = [(1, 64), (64, 64), (64, 64), (64, 64), (64, 128), (128, 128), (128, 128), (128, 128)]
        for name, (i, o) in zip(GGUF_LAYERS[:8], chans):
            setattr(self, name, nn.Conv2d(i, o, 3, padding=1))
        self.convPa = nn.Conv2d(128, 256, 3, padding=1)
        self.convPb = nn.Conv2d(256, 65, 1)
        self.convDa = nn.Conv2d(128, 256, 3, padding=1)
        self.convDb = nn.Conv2d(256, 256, 1)

    def forward(self, x):
        for i, name in enumerate(GGUF_LAYERS[:8]):
            x = F.relu(getattr(self, name)(x))
            if i in (1, 3, 5):
                x = F.max_pool2d(x, 2, 2)
        semi = self.convPb(F.relu(self.convPa(x)))
        desc = self.convDb(F.relu(self.convDa(x)))
        desc = desc / desc.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return semi, desc


def load_grey(path, w, h):
    from PIL import Image  # noqa: imported lazily: only the benchmark needs it
    img = Image.open(path).convert("RGB")
    if img.size != (w, h):
        img = img.resize((w, h), Image.BILINEAR)
    a = np.asarray(img, dtype=np.float32)
    return (0.299 * a[..., 0] + 0.587 * a[..., 1] + 0.114 * a[..., 2]) / 255.0


def pad8(img):
    h, w = img.shape
    h8, w8 = -(-h // CELL) * CELL, -(-w // CELL) * CELL
    return np.pad(img, ((0, h8 - h), (0, w8 - w)), mode="edge")


def postprocess(semi, desc, w, h, thresh=0.015, nms=4, border=4, top_k=None):
    semi = semi[0]
    e = np.exp(semi - semi.max(axis=0, keepdims=True))
    p = (e / e.sum(axis=0, keepdims=True))[:-1]
    hc, wc = p.shape[1:]
    heat = p.transpose(1, 2, 0).reshape(hc, wc, CELL, CELL).transpose(0, 2, 1, 3).reshape(hc * CELL, wc * CELL)
    heat = heat[:h, :w]
    ys, xs = np.where(heat >= thresh)
    scores = heat[ys, xs]
    order = np.argsort(-scores, kind="stable")
    grid = np.zeros((h + 2 * nms, w + 2 * nms), dtype=np.int8)
    grid[ys + nms, xs + nms] = 1
    keep = []
    for i in order:
        y, x = ys[i] + nms, xs[i] + nms
        if grid[y, x] == 1:
            grid[y - nms:y + nms + 1, x - nms:x + nms + 1] = 0
            keep.append(i)
    keep = np.array(keep, dtype=np.int64)
    kx, ky, ks = xs[keep], ys[keep], scores[keep]
    ok = (kx >= border) & (kx < w - border) & (ky >= border) & (ky < h - border)
    kx, ky, ks = kx[ok], ky[ok], ks[ok]
    if top_k is not None:
        kx, ky, ks = kx[:top_k], ky[:top_k], ks[:top_k]
    H8, W8 = hc * CELL, wc * CELL
    grid_pts = torch.from_numpy(np.stack([kx / (W8 / 2.0) - 1.0, ky / (H8 / 2.0) - 1.0], -1).astype(np.float32))
    d = F.grid_sample(torch.from_numpy(desc), grid_pts.view(1, 1, -1, 2), align_corners=True)
    d = d.reshape(desc.shape[1], -1)
    d = d / d.norm(dim=0, keepdim=True).clamp_min(1e-12)
    return np.stack([kx, ky, ks], 1), d.numpy().T


def flops(w8, h8):
    total = 0.0
    chans = [(1, 64), (64, 64), (64, 64), (64, 64), (64, 128), (128, 128), (128, 128), (128, 128)]
    for i, (ci, co) in enumerate(chans):
        s = 2 ** (i // 2)
        total += 2 * ci * co * 9 * (w8 // s) * (h8 // s)
    px = (w8 // 8) * (h8 // 8)
    total += 2 * px * (128 * 256 * 9 + 256 * 65 + 128 * 256 * 9 + 256 * 256)
    return total


class Int8SuperPointV1:
    """SuperPoint v1 on oneDNN's quantised convolutions (see the module docstring)."""

    def __init__(self, net, scales_path):
        sc = json.load(open(scales_path))
        if sc.get("format") != "ssp-int8-scales" or sc.get("arch") != "sp-v1":
            raise SystemExit(f"{scales_path}: not an sp-v1 int8 scales file")
        out = {l["name"]: float(l["out_scale"]) for l in sc["layers"]}
        x_in = float(sc["input_scale"])
        self.input_scale = x_in
        self.layers = {}
        prev = x_in
        for name in GGUF_LAYERS[:8]:
            self.layers[name] = self._layer(getattr(net, name), prev, out[name])
            prev = out[name]
        enc = prev
        self.layers["convPa"] = self._layer(net.convPa, enc, out["convPa"])
        self.layers["convPb"] = self._layer(net.convPb, out["convPa"], None)
        self.layers["convDa"] = self._layer(net.convDa, enc, out["convDa"])
        self.layers["convDb"] = self._layer(net.convDb, out["convDa"], None)
        self.packed = {}

    @staticmethod
    def _layer(conv, x_scale, out_scale):
        w = conv.weight.detach().float()
        s = w.abs().amax(dim=(1, 2, 3)) / 127.0
        s = torch.where(s > 0, s, torch.ones_like(s))
        wq = torch.clamp(torch.round(w / s.view(-1, 1, 1, 1)), -127, 127).to(torch.int8).contiguous()
        return dict(w=wq, s=s.contiguous(), zp=torch.zeros(w.shape[0], dtype=torch.int64),
                    b=conv.bias.detach().float(), x_scale=x_scale, out_scale=out_scale,
                    pad=[conv.padding[0], conv.padding[1]])

    def _conv(self, name, q):
        l = self.layers[name]
        key = (name, tuple(q.shape))
        if key not in self.packed:
            self.packed[key] = torch.ops.onednn.qconv_prepack(
                l["w"], l["s"], l["x_scale"], 0, [1, 1], l["pad"], [1, 1], 1, list(q.shape))
        f32 = l["out_scale"] is None
        return torch.ops.onednn.qconv_pointwise(
            q, l["x_scale"], 0, self.packed[key], l["s"], l["zp"], l["b"], [1, 1], l["pad"], [1, 1], 1,
            1.0 if f32 else l["out_scale"], 0, torch.float32 if f32 else torch.uint8,
            "none" if f32 else "relu", [], "")

    def __call__(self, x):
        q = torch.clamp(torch.round(x / self.input_scale), 0, 255).to(torch.uint8)
        q = q.contiguous(memory_format=torch.channels_last)
        for i, name in enumerate(GGUF_LAYERS[:8]):
            q = self._conv(name, q)
            if i in (1, 3, 5):
                q = torch.ops.quantized.max_pool2d(q, [2, 2], [2, 2], [0, 0], [1, 1], False)
        semi = self._conv("convPb", self._conv("convPa", q))
        desc = self._conv("convDb", self._conv("convDa", q))
        desc = desc / desc.norm(dim=1, keepdim=True).clamp_min(1e-12)
        return semi, desc


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--weights", required=True)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--iters", type=int, default=10)
    ap.add_argument("--warmup", type=int, default=2)
    ap.add_argument("--precisions", default="f32,bf16")
    ap.add_argument("--images", required=True, help="comma-separated, one per size")
    ap.add_argument("--int8-scales", help="scales file for precision int8")
    ap.add_argument("--save-state-dict", help="also torch.save the network's state dict here")
    a = ap.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    net = SuperPointV1().eval()
    sd = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in state_dict(a.weights).items()}
    net.load_state_dict(sd, strict=True)
    rows = []
    cases = [(p, cl) for p in a.precisions.split(",") for cl in (False, True)]
    for prec, channels_last in cases:
        if prec == "int8":
            if not channels_last or not a.int8_scales:
                continue
            m = Int8SuperPointV1(net, a.int8_scales)
            dtype = torch.float32
        else:
            dtype = {"f32": torch.float32, "bf16": torch.bfloat16}.get(prec)
            if dtype is None:
                continue
            m = SuperPointV1().eval()
            m.load_state_dict(sd)
            m = m.to(dtype)
        fmt = torch.channels_last if channels_last else torch.contiguous_format
        if prec != "int8":
            m = m.to(memory_format=fmt)
        for (w, h), path in zip(SIZES, a.images.split(",")):
            img = pad8(load_grey(path, w, h))
            h8, w8 = img.shape
            net_t, post_t, post1k_t = [], [], []
            net_cpu = 0.0
            n = 0
            with torch.inference_mode():
                for it in range(a.warmup + a.iters):
                    t0 = time.perf_counter()
                    c0 = time.process_time()
                    x = torch.from_numpy(img).view(1, 1, h8, w8).to(dtype).contiguous(memory_format=fmt)
                    semi, desc = m(x)
                    semi = semi.float().numpy()
                    desc = desc.float().numpy()
                    t1 = time.perf_counter()
                    c1 = time.process_time()
                    pts, _ = postprocess(semi, desc, w, h)
                    t2 = time.perf_counter()
                    postprocess(semi, desc, w, h, top_k=1000)
                    t3 = time.perf_counter()
                    if it >= a.warmup:
                        net_t.append(t1 - t0)
                        net_cpu += c1 - c0
                        post_t.append(t2 - t1)
                        post1k_t.append(t3 - t2)
                    n = len(pts)
            net_ms = 1e3 * float(np.median(net_t))
            fl = flops(w8, h8)
            rows.append({
                "impl": "pytorch-cl" if channels_last else "pytorch",
                "precision": prec,
                "width": w,
                "height": h,
                "threads": a.threads,
                "network_ms": net_ms,
                "network_min_ms": 1e3 * float(np.min(net_t)),
                "network_cpu_ms": 1e3 * net_cpu / a.iters,
                "post_ms": 1e3 * float(np.median(post_t)),
                "post_1000_ms": 1e3 * float(np.median(post1k_t)),
                "keypoints": n,
                "gflop": fl / 1e9,
                "gflops_per_s": fl / 1e9 / (net_ms / 1e3),
            })
    if a.save_state_dict:
        torch.save(net.state_dict(), a.save_state_dict)
    json.dump({"torch": torch.__version__, "rows": rows}, sys.stdout)


if __name__ == "__main__":
    main()
