//! TEMPORARY: bit-exact fingerprints of the kernels' outputs, to compare before / after a
//! refactor. Not to be committed.

use candle_core::{Tensor, Var};
use unidwm_kernels::bf16::{self, Compute};
use unidwm_kernels::conv::{self, Conv2d, DepthwiseConv2d, GroupedPointwise, PatchConvTranspose2d};
use unidwm_kernels::ops;
use unidwm_kernels::testing::uniform;

fn fp(t: &Tensor) -> String {
    let v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let mut h: u64 = 0xcbf29ce484222325;
    for x in &v {
        for b in x.to_bits().to_le_bytes() {
            h ^= b as u64;
            h = h.wrapping_mul(0x100000001b3);
        }
    }
    format!("{:?} {:016x}", t.dims(), h)
}

#[test]
fn golden() {
    let mut lines = Vec::new();
    let mut put = |name: String, t: &Tensor| lines.push(format!("{name} {}", fp(t)));
    // Dense convs: winograd (k=3), rows (k=5, 7), linear (k=1), torch (stride 2).
    for (k, stride, n, h, w, ci, co) in [
        (3, 1, 2, 7, 9, 5, 7),
        (3, 1, 1, 40, 30, 16, 24),
        (3, 1, 2, 33, 17, 3, 300),
        (5, 1, 2, 6, 9, 3, 2),
        (5, 1, 1, 37, 41, 8, 12),
        (7, 1, 1, 20, 30, 4, 1100),
        (1, 1, 2, 6, 9, 6, 4),
        (3, 2, 2, 7, 9, 5, 7),
    ] {
        let x = uniform(&[n, h, w, ci], 1, 1.0);
        let wt = uniform(&[co, ci, k, k], 2, 0.3);
        let b = uniform(&[co], 3, 1.0);
        for bias in [true, false] {
            let conv =
                Conv2d::from_torch(&wt, bias.then_some(&b), stride, Compute::F32).unwrap();
            put(
                format!("conv k{k} s{stride} {n}x{h}x{w}x{ci}->{co} b{bias}"),
                &conv.forward(&x).unwrap(),
            );
        }
        // Training path (im2col), values and gradients.
        let xv = Var::from_tensor(&x).unwrap();
        let wv = Var::from_tensor(&wt).unwrap();
        let bv = Var::from_tensor(&b).unwrap();
        let conv = Conv2d::from_torch(&wv, Some(&bv), stride, Compute::F32).unwrap();
        let y = conv.forward(&xv).unwrap();
        put(format!("im2col k{k} s{stride} {co}"), &y);
        let probe = uniform(y.dims(), 9, 1.0);
        let g = y.mul(&probe).unwrap().sum_all().unwrap().backward().unwrap();
        for (i, v) in [&xv, &wv, &bv].into_iter().enumerate() {
            put(format!("im2col grad{i} k{k} s{stride}"), g.get(v).unwrap());
        }
    }
    for (k, bias, c) in [(3, true, 37), (5, false, 64), (1, true, 8), (7, true, 5)] {
        let x = uniform(&[2, 13, 11, c], 4, 1.0);
        let wt = uniform(&[c, 1, k, k], 5, 1.0);
        let b = uniform(&[c], 6, 1.0);
        let conv = DepthwiseConv2d::from_torch(&wt, bias.then_some(&b)).unwrap();
        put(format!("dw k{k} {bias}"), &conv.forward(&x).unwrap());
        put(format!("dwref k{k} {bias}"), &conv.forward_reference(&x).unwrap());
    }
    for (ci, co, g) in [(12, 12, 4), (64, 128, 8), (6, 9, 3)] {
        let x = uniform(&[2, 7, 5, ci], 7, 1.0);
        let wt = uniform(&[co, ci / g, 1, 1], 8, 1.0);
        let conv = GroupedPointwise::from_torch(&wt, g, Compute::F32).unwrap();
        put(format!("gp {ci} {co} {g}"), &conv.forward(&x).unwrap());
    }
    for (k, bias) in [(2, true), (4, false)] {
        let x = uniform(&[2, 3, 4, 5], 10, 1.0);
        let wt = uniform(&[5, 3, k, k], 11, 1.0);
        let b = uniform(&[3], 12, 1.0);
        let conv = PatchConvTranspose2d::from_torch(&wt, bias.then_some(&b), Compute::F32).unwrap();
        put(format!("patch {k} {bias}"), &conv.forward(&x).unwrap());
    }
    let x = uniform(&[2, 4, 6, 24], 13, 1.0);
    put("unshuffle".into(), &conv::pixel_unshuffle(&x, 2).unwrap());
    put("shuffle".into(), &conv::pixel_shuffle(&x, 2).unwrap());
    put("gmean".into(), &conv::channel_group_mean(&x, 4).unwrap());
    put("rep".into(), &conv::channel_repeat_interleave(&x, 3).unwrap());
    let xv = Var::from_tensor(&x).unwrap();
    for (i, f) in [
        conv::pixel_unshuffle as fn(&Tensor, usize) -> candle_core::Result<Tensor>,
        conv::pixel_shuffle,
        conv::channel_group_mean,
        conv::channel_repeat_interleave,
    ]
    .into_iter()
    .enumerate()
    {
        let y = f(&xv, 2).unwrap();
        let probe = uniform(y.dims(), 14, 1.0);
        let g = y.mul(&probe).unwrap().sum_all().unwrap().backward().unwrap();
        put(format!("rearr grad {i}"), g.get(&xv).unwrap());
    }
    let x = uniform(&[2, 5, 7, 6], 15, 1.0);
    for (h, w) in [(10, 14), (23, 9), (1, 3), (5, 7)] {
        put(
            format!("resize {h} {w}"),
            &conv::resize_bilinear_align_corners(&x, h, w).unwrap(),
        );
        let xv = Var::from_tensor(&x).unwrap();
        let y = conv::resize_bilinear_align_corners(&xv, h, w).unwrap();
        put(format!("resize tracked {h} {w}"), &y);
    }
    for (h, w, linear, heads, d) in [
        (3, 5, true, 3, 4),
        (2, 2, false, 3, 4),
        (8, 9, true, 2, 32),
        (5, 6, false, 4, 8),
        (1, 3, false, 1, 4),
    ] {
        let qkv = uniform(&[2, h, w, heads * 3 * d], 16, 1.0);
        put(
            format!("sana {h} {w} {linear} {heads} {d}"),
            &ops::sana_attention(&qkv, d, linear, Compute::F32).unwrap(),
        );
        put(
            format!("sanaref {h} {w} {linear}"),
            &ops::sana_attention_reference(&qkv, d, linear).unwrap(),
        );
    }
    // bf16 kernels, where this CPU has them.
    let kernels = bf16::features().kernels();
    lines.push(format!("bf16 kernels here: {kernels:?}"));
    for kernel in kernels {
        let c = Compute::Bf16(kernel);
        let mut put = |name: String, t: &Tensor| lines.push(format!("{name} {}", fp(t)));
        for (k, n, h, w, ci, co) in [
            (3, 1, 40, 30, 16, 24),
            (5, 1, 37, 41, 8, 40),
            (1, 2, 6, 9, 6, 4),
        ] {
            let x = uniform(&[n, h, w, ci], 1, 1.0);
            let wt = uniform(&[co, ci, k, k], 2, 0.3);
            let b = uniform(&[co], 3, 1.0);
            let conv = Conv2d::from_torch(&wt, Some(&b), 1, c).unwrap();
            put(format!("{c} conv k{k}"), &conv.forward(&x).unwrap());
        }
        let x = uniform(&[2, 7, 5, 64], 7, 1.0);
        let wt = uniform(&[128, 8, 1, 1], 8, 1.0);
        let conv = GroupedPointwise::from_torch(&wt, 8, c).unwrap();
        put(format!("{c} gp"), &conv.forward(&x).unwrap());
        for (h, w, linear, heads, d) in [(8, 9, true, 2, 32), (3, 5, true, 3, 4)] {
            let qkv = uniform(&[2, h, w, heads * 3 * d], 16, 1.0);
            put(
                format!("{c} sana {h} {w}"),
                &ops::sana_attention(&qkv, d, linear, c).unwrap(),
            );
        }
        // Raw GEMMs: ragged, strided, read_dst on / off, k = 0.
        for (m, n, k, read_dst, parallel) in [
            (130, 290, 65, true, true),
            (29, 70, 90, true, false),
            (64, 64, 64, false, true),
            (5, 7, 0, true, false),
            (33, 47, 100, false, false),
        ] {
            let a = uniform(&[m * k + 1], 20, 1.0).to_vec1::<f32>().unwrap();
            let bm = uniform(&[k * n + 1], 21, 1.0).to_vec1::<f32>().unwrap();
            let ld = n + 3;
            for dst_cs in [1isize, 2] {
                let mut dst = uniform(&[m * ld * 2 + 2], 22, 1.0).to_vec1::<f32>().unwrap();
                let packed = unsafe { bf16::PackedB::pack(k, n, bm.as_ptr(), n as isize, 1) };
                unsafe {
                    bf16::gemm::matmul_packed(
                        kernel,
                        m,
                        n,
                        dst.as_mut_ptr(),
                        dst_cs,
                        ld as isize * 2,
                        read_dst,
                        a.as_ptr(),
                        1,
                        k as isize,
                        &packed,
                        0.5,
                        1.25,
                        parallel,
                    );
                }
                let len = dst.len();
                put(
                    format!("{c} gemm {m} {n} {k} {read_dst} {dst_cs}"),
                    &Tensor::from_vec(dst, len, &candle_core::Device::Cpu).unwrap(),
                );
            }
        }
    }
    let text = lines.join("\n") + "\n";
    let path = std::env::var("GOLDEN_OUT").unwrap_or_else(|_| "/tmp/golden.txt".into());
    std::fs::write(path, text).unwrap();
}
