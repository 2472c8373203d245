//! One attention head in AVX512-BF16 for head widths that the bf16 GEMM's 32-wide blocks do not
//! divide (the paper trajectory DiT's heads of 42): both products on `vdpbf16ps` with the
//! width padded only to the next pair (k of `q k^T`) and the next 16 lanes (columns of `p v`),
//! where the GEMM would pad 42 to 64 and ran slower than f32 (`dit_ops_bench`).
//!
//! The head runs 8 queries at a time, flash-style: their scores against every key (f32, in
//! L1, in base 2: the scale times log2 e), softmax numerators in f32 rounded to bf16 pairs as
//! they are made, then `p v` scaled by each row's inverse sum on the way out. Rounding is autocast's: q, k, v and the numerators to
//! bf16, products summed in f32; the normalising sum is of the unrounded numerators, as in the
//! f32 path.

use std::arch::x86_64::*;

use crate::bf16::gemm::PAIR_INTERLEAVE;
use crate::precision::features;

/// Queries per pass (8 rows of accumulators).
const ROWS: usize = 8;
/// f32 lanes of one accumulator, and keys per packed key group.
const LANES: usize = 16;
/// Output column groups per `p v` pass: 8 x 3 accumulators of 16 lanes.
const MAX_GROUPS: usize = 3;

/// Whether this CPU runs the kernel (AVX512F, AVX512BW for the pair interleave, AVX512-BF16).
pub(crate) fn available() -> bool {
    static OK: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *OK.get_or_init(|| features().avx512_bf16 && std::is_x86_feature_detected!("avx512bw"))
}

/// Rows of one head read where they lie: row `i`'s `width` values at `ptr + i * stride`.
#[derive(Clone, Copy)]
pub(crate) struct HeadRows {
    pub ptr: *const f32,
    pub stride: usize,
}

/// One head's problem: `t` queries, `s` keys, `width` values per row.
#[derive(Clone, Copy)]
pub(crate) struct HeadShape {
    pub t: usize,
    pub s: usize,
    pub width: usize,
    pub scale: f32,
    /// Query i sees keys `..= i + s - t`.
    pub causal: bool,
}

impl HeadShape {
    /// u32 pairs per row of q or k, padded to whole 16-value conversions.
    fn width_pairs(&self) -> usize {
        self.width.div_ceil(LANES) * LANES / 2
    }
    /// Keys rounded up to whole key groups (the score rows' length).
    fn keys_padded(&self) -> usize {
        self.s.next_multiple_of(LANES)
    }
    /// u32 pairs of keys: the k of `p v`.
    fn key_pairs(&self) -> usize {
        self.s.div_ceil(2)
    }
    /// Output column groups of 16.
    fn column_groups(&self) -> usize {
        self.width.div_ceil(LANES)
    }
    /// u32 words of working memory [`attend_head`] needs.
    pub fn scratch_len(&self) -> usize {
        let t_rows = self.t.next_multiple_of(ROWS);
        let pair_row = self.key_pairs().next_multiple_of(LANES);
        t_rows * self.width_pairs()                     // q pairs
            + self.s * self.width_pairs()               // k pairs, by row
            + self.keys_padded() * self.width_pairs()   // k pairs, by key group
            + self.key_pairs() * self.column_groups() * LANES // v pairs
            + ROWS * self.keys_padded()                 // one pass's scores
            + ROWS * pair_row // one pass's numerators in bf16
    }
}

/// Writes `softmax(q k^T * scale [+ mask]) v` of one head to `out` (row `i` at
/// `out + i * out_stride`, `width` values).
///
/// # Safety
/// [`available`]; `q` has `t` rows and `k`, `v` `s` rows of `width` readable f32; `out` has `t`
/// such rows writable, touched by no one else meanwhile; `scratch` holds
/// [`HeadShape::scratch_len`] words.
pub(crate) unsafe fn attend_head(
    shape: HeadShape,
    [q, k, v]: [HeadRows; 3],
    out: *mut f32,
    out_stride: usize,
    scratch: &mut [u32],
) {
    assert!(scratch.len() >= shape.scratch_len() && shape.s > 0);
    let wp = shape.width_pairs();
    let (qp, rest) = scratch.split_at_mut(shape.t.next_multiple_of(ROWS) * wp);
    let (k_rows, rest) = rest.split_at_mut(shape.s * wp);
    let (kp, rest) = rest.split_at_mut(shape.keys_padded() * wp);
    let (vp, rest) = rest.split_at_mut(shape.key_pairs() * shape.column_groups() * LANES);
    let (scores, pp) = rest.split_at_mut(ROWS * shape.keys_padded());
    pack_rows(q, shape.t, shape.width, qp, wp);
    pack_rows(k, shape.s, shape.width, k_rows, wp);
    group_keys(k_rows, shape.s, wp, kp);
    pack_values(v, shape, vp);
    let scores = &mut *(scores as *mut [u32] as *mut [f32]);
    let (padded, pair_row) = (
        shape.keys_padded(),
        shape.key_pairs().next_multiple_of(LANES),
    );
    for i0 in (0..shape.t).step_by(ROWS) {
        score_pass(shape, &qp[i0 * wp..], kp, scores);
        let inv_sums: [f32; ROWS] = std::array::from_fn(|r| {
            let visible = if shape.causal {
                (i0 + r + 1 + shape.s - shape.t).min(shape.s)
            } else {
                shape.s
            };
            let row = &scores[r * padded..][..padded];
            numerator_pairs(row, visible, &mut pp[r * pair_row..][..pair_row])
        });
        let (rows, dst) = (ROWS.min(shape.t - i0), out.add(i0 * out_stride));
        value_pass(
            shape,
            (pp, pair_row),
            vp,
            &inv_sums,
            (dst, out_stride, rows),
        );
    }
}

/// Scores of 8 queries (pairs at `qp`, `width_pairs` apart) against every key into `scores`
/// (8 rows of `keys_padded`).
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn score_pass(shape: HeadShape, qp: &[u32], kp: &[u32], scores: &mut [f32]) {
    let wp = shape.width_pairs();
    let pairs = shape.width.div_ceil(2);
    let groups = shape.keys_padded() / LANES;
    // Scores in base 2, for the exp of `numerator_pairs`.
    let scale = [shape.scale * std::f32::consts::LOG2_E; ROWS];
    let a = Lhs {
        ptr: qp.as_ptr(),
        row: wp,
    };
    let c = Dst {
        ptr: scores.as_mut_ptr(),
        row: shape.keys_padded(),
        rows: ROWS,
        last_mask: u16::MAX,
    };
    let mut g = 0;
    while g < groups {
        let b = Rhs {
            ptr: kp.as_ptr().add(g * wp * LANES),
            pair: LANES,
            group: wp * LANES,
        };
        let c = Dst {
            ptr: c.ptr.add(g * LANES),
            ..c
        };
        if g + 2 <= groups {
            tile::<2>(pairs, a, b, c, &scale);
            g += 2;
        } else {
            tile::<1>(pairs, a, b, c, &scale);
            g += 1;
        }
    }
}

/// Rows `0..rows` of `out` (`out_stride` apart) = (numerator pairs `pp`, `pair_row` apart) `v`,
/// each row times its inverse sum.
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn value_pass(
    shape: HeadShape,
    (pp, pair_row): (&[u32], usize),
    vp: &[u32],
    inv_sums: &[f32; ROWS],
    (out, out_stride, rows): (*mut f32, usize, usize),
) {
    let groups = shape.column_groups();
    let a = Lhs {
        ptr: pp.as_ptr(),
        row: pair_row,
    };
    let mut g = 0;
    while g < groups {
        let n = MAX_GROUPS.min(groups - g);
        let last = shape.width - (g + n - 1) * LANES;
        let c = Dst {
            ptr: out.add(g * LANES),
            row: out_stride,
            rows,
            last_mask: if last >= LANES {
                u16::MAX
            } else {
                (1u16 << last) - 1
            },
        };
        let b = Rhs {
            ptr: vp.as_ptr().add(g * LANES),
            pair: groups * LANES,
            group: LANES,
        };
        let pairs = shape.key_pairs();
        match n {
            3 => tile::<3>(pairs, a, b, c, inv_sums),
            2 => tile::<2>(pairs, a, b, c, inv_sums),
            _ => tile::<1>(pairs, a, b, c, inv_sums),
        }
        g += n;
    }
}

/// 8 rows of bf16 pairs, row `r`'s pair `p` at `ptr + r * row + p`.
#[derive(Clone, Copy)]
struct Lhs {
    ptr: *const u32,
    row: usize,
}

/// Packed pairs: 16 lanes of group `g`, pair `p` at `ptr + p * pair + g * group`.
#[derive(Clone, Copy)]
struct Rhs {
    ptr: *const u32,
    pair: usize,
    group: usize,
}

/// Where a tile's rows go: row `r` at `ptr + r * row`, the first `rows` of the 8, the last
/// group's lanes under `last_mask`.
#[derive(Clone, Copy)]
struct Dst {
    ptr: *mut f32,
    row: usize,
    rows: usize,
    last_mask: u16,
}

/// `c[r] = row_scale[r] * sum_p a[r, p] . b[p]` for 8 rows and `NG` groups of 16 columns.
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn tile<const NG: usize>(pairs: usize, a: Lhs, b: Rhs, c: Dst, row_scale: &[f32; ROWS]) {
    let mut acc = [[_mm512_setzero_ps(); NG]; ROWS];
    // One pointer per row, each stepped on its own (see the GEMM kernel's `pass`).
    let a_rows: [*const u32; ROWS] = std::array::from_fn(|r| a.ptr.add(r * a.row));
    for p in 0..pairs {
        let bp = b.ptr.add(p * b.pair);
        let bv: [__m512bh; NG] = std::array::from_fn(|g| {
            std::mem::transmute(_mm512_loadu_si512(bp.add(g * b.group) as *const __m512i))
        });
        for (acc, row) in acc.iter_mut().zip(a_rows) {
            let av: __m512bh = std::mem::transmute(_mm512_set1_epi32(row.add(p).read() as i32));
            for (acc, bv) in acc.iter_mut().zip(bv) {
                *acc = _mm512_dpbf16_ps(*acc, av, bv);
            }
        }
    }
    for (r, acc) in acc.iter().enumerate().take(c.rows) {
        let scale = _mm512_set1_ps(row_scale[r]);
        let dst = c.ptr.add(r * c.row);
        for (g, acc) in acc.iter().enumerate() {
            let (at, v) = (dst.add(g * LANES), _mm512_mul_ps(*acc, scale));
            // Whole groups unmasked: AMD's store-to-load forwarding skips masked stores, and
            // the softmax reads the scores right after.
            if g + 1 < NG || c.last_mask == u16::MAX {
                _mm512_storeu_ps(at, v);
            } else {
                _mm512_mask_storeu_ps(at, c.last_mask, v);
            }
        }
    }
}

/// 16 f32 from `src` (the first `n` of them, zeros after) rounded to 16 bf16.
#[target_feature(enable = "avx512f,avx512bf16")]
#[inline]
unsafe fn round16(src: *const f32, n: usize) -> __m256i {
    let mask = if n >= LANES {
        u16::MAX
    } else {
        (1u16 << n) - 1
    };
    std::mem::transmute(_mm512_cvtneps_pbh(_mm512_maskz_loadu_ps(mask, src)))
}

/// `rows` rows of `width` f32 to bf16 pairs, `wp` words a row (zero-padded), and the rows up
/// to the next multiple of 8 as zeros (the queries a last pass computes and drops).
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn pack_rows(src: HeadRows, rows: usize, width: usize, dst: &mut [u32], wp: usize) {
    for (i, row) in dst.chunks_exact_mut(wp).enumerate() {
        let out = row.as_mut_ptr() as *mut __m256i;
        for c in 0..wp * 2 / LANES {
            let v = if i < rows {
                round16(
                    src.ptr.add(i * src.stride + c * LANES),
                    width.saturating_sub(c * LANES),
                )
            } else {
                _mm256_setzero_si256()
            };
            _mm256_storeu_si256(out.add(c), v);
        }
    }
}

/// Key pairs by row (`wp` words each) into groups of 16 keys: group `g`, pair `p`, lane `l` =
/// key `16 g + l`'s pair `p` (zero past the last key).
fn group_keys(k_rows: &[u32], s: usize, wp: usize, kp: &mut [u32]) {
    for (g, group) in kp.chunks_exact_mut(wp * LANES).enumerate() {
        for (p, lanes) in group.chunks_exact_mut(LANES).enumerate() {
            for (l, lane) in lanes.iter_mut().enumerate() {
                let key = g * LANES + l;
                *lane = if key < s { k_rows[key * wp + p] } else { 0 };
            }
        }
    }
}

/// Values as `p v`'s packed rhs: pair `jp`, group `g`, lane `l` = `(v[2 jp, c], v[2 jp + 1, c])`
/// for column `c = 16 g + l` (zero past the last row or column).
#[target_feature(enable = "avx512f,avx512bw,avx512bf16")]
unsafe fn pack_values(v: HeadRows, shape: HeadShape, vp: &mut [u32]) {
    let idx = _mm512_loadu_si512(PAIR_INTERLEAVE.as_ptr() as *const __m512i);
    let groups = shape.column_groups();
    for jp in 0..shape.key_pairs() {
        let (r0, r1) = (2 * jp, 2 * jp + 1);
        for g in 0..groups {
            let n = shape.width - g * LANES;
            let mask = if n >= LANES {
                u16::MAX
            } else {
                (1u16 << n) - 1
            };
            let load = |r: usize| {
                if r < shape.s {
                    _mm512_maskz_loadu_ps(mask, v.ptr.add(r * v.stride + g * LANES))
                } else {
                    _mm512_setzero_ps()
                }
            };
            // Lower half row r0, upper half row r1, then interleaved by 16-bit lanes.
            let both: __m512i = std::mem::transmute(_mm512_cvtne2ps_pbh(load(r1), load(r0)));
            let dst = vp.as_mut_ptr().add((jp * groups + g) * LANES) as *mut __m512i;
            _mm512_storeu_si512(dst, _mm512_permutexvar_epi16(idx, both));
        }
    }
}

/// Softmax numerators `2^(x - max)` of one row of base-2 scores over its first `visible`
/// keys, rounded to bf16 pairs into `dst` (zeros after them); returns 1 / their sum, the sum
/// of the unrounded values. The exp is `vscalefps` of a degree-5 polynomial in the fraction
/// (relative error 2.3e-7, that of the f32 path's `fast_exp`; degree 4's 2.7e-6 moved ten
/// times more numerators across a bf16 rounding boundary), in 9 operations where `fast_exp`
/// takes 20 and took half of this kernel's time (`dit_ops_bench`, Zen 5).
#[target_feature(enable = "avx512f,avx512bf16")]
unsafe fn numerator_pairs(row: &[f32], visible: usize, dst: &mut [u32]) -> f32 {
    let mask = |c: usize| {
        let n = visible.saturating_sub(c * LANES);
        if n >= LANES {
            u16::MAX
        } else {
            (1u16 << n) - 1
        }
    };
    let chunks = visible.div_ceil(LANES);
    let mut max = _mm512_set1_ps(f32::NEG_INFINITY);
    for c in 0..chunks {
        let x = _mm512_mask_loadu_ps(max, mask(c), row.as_ptr().add(c * LANES));
        max = _mm512_max_ps(max, x);
    }
    let max = _mm512_set1_ps(_mm512_reduce_max_ps(max));
    let (mut sum, out) = (_mm512_setzero_ps(), dst.as_mut_ptr() as *mut __m256i);
    for c in 0..chunks {
        let y = _mm512_sub_ps(_mm512_loadu_ps(row.as_ptr().add(c * LANES)), max);
        let n = _mm512_roundscale_ps::<{ _MM_FROUND_TO_NEAREST_INT | _MM_FROUND_NO_EXC }>(y);
        let f = _mm512_sub_ps(y, n);
        let mut p = _mm512_set1_ps(EXP2_POLY[5]);
        for coeff in EXP2_POLY[..5].iter().rev() {
            p = _mm512_fmadd_ps(p, f, _mm512_set1_ps(*coeff));
        }
        let e = _mm512_maskz_mov_ps(mask(c), _mm512_scalef_ps(p, n));
        sum = _mm512_add_ps(sum, e);
        let rounded: __m256i = std::mem::transmute(_mm512_cvtneps_pbh(e));
        _mm256_storeu_si256(out.add(c), rounded);
    }
    for c in chunks..dst.len() * 2 / LANES {
        _mm256_storeu_si256(out.add(c), _mm256_setzero_si256());
    }
    1.0 / _mm512_reduce_add_ps(sum)
}

/// 2^f on [-1/2, 1/2], lowest order first: a relative-error minimax fit of degree 5.
const EXP2_POLY: [f32; 6] = [
    1.000_000_1,
    0.693_146_94,
    0.240_221_2,
    0.055_507_135,
    0.009_675_542,
    0.001_327_646_5,
];

#[cfg(test)]
mod tests {
    use candle_core::{DType, Tensor, D};

    use crate::ops::{attention, packed_attention};
    use crate::precision::{Compute, Kernel};
    use crate::testing::{max_abs_diff, mean_abs_diff, merge_heads, split_qkv, uniform};

    /// What the kernel computes, composed in Candle: q, k, v rounded to bf16, f32 scores,
    /// softmax numerators rounded to bf16 for `p v`, divided by the sum of the unrounded ones.
    fn rounded_reference(q: &Tensor, k: &Tensor, v: &Tensor, causal: bool) -> Tensor {
        let round = |x: &Tensor| {
            x.to_dtype(DType::BF16)
                .unwrap()
                .to_dtype(DType::F32)
                .unwrap()
        };
        let (t, s, hd) = (
            q.dim(D::Minus2).unwrap(),
            k.dim(D::Minus2).unwrap(),
            q.dim(D::Minus1).unwrap(),
        );
        let scores = (round(q).matmul(&round(k).t().unwrap()).unwrap()
            * (1.0 / (hd as f64).sqrt()))
        .unwrap();
        let mask: Vec<f32> = (0..t)
            .flat_map(|i| {
                (0..s).map(move |j| {
                    if causal && j > i + s - t {
                        f32::NEG_INFINITY
                    } else {
                        0.0
                    }
                })
            })
            .collect();
        let mask = Tensor::from_vec(mask, (t, s), q.device()).unwrap();
        let scores = scores.broadcast_add(&mask).unwrap();
        let max = scores.max_keepdim(D::Minus1).unwrap();
        let numerators = scores.broadcast_sub(&max).unwrap().exp().unwrap();
        let sums = numerators.sum_keepdim(D::Minus1).unwrap();
        round(&numerators)
            .matmul(&round(v))
            .unwrap()
            .broadcast_div(&sums)
            .unwrap()
    }

    /// `fast` against the rounded reference: f32 sums in another order round a few numerators
    /// to the neighbouring bf16 (2^-8 of one, times a value of at most `V_MAX`, is the most one
    /// such flip moves an output), so the largest error is bounded by one flip and the mean,
    /// which a wrong element or a lost key would raise, must stay far below what bf16's rounding
    /// itself moves the outputs by (`f32`, the unrounded result, against the reference).
    fn assert_rounded_alike(fast: &Tensor, reference: &Tensor, f32: &Tensor, what: &str) {
        let (max, mean) = (
            max_abs_diff(fast, reference),
            mean_abs_diff(fast, reference),
        );
        let rounding = mean_abs_diff(f32, reference);
        println!("{what}: max {max}, mean {mean}, rounding {rounding}");
        assert!(
            max <= V_MAX / 256.0,
            "{what}: {max} from the rounded reference"
        );
        assert!(
            mean <= rounding / 100.0,
            "{what}: mean {mean}, rounding's {rounding}"
        );
    }

    /// The inputs' half width.
    const V_MAX: f32 = 3.0;

    fn skip_unless_available(test: &str) -> bool {
        if super::available() {
            return false;
        }
        println!(
            "SKIPPED {test} on the narrow-head kernel: this CPU lacks AVX512-BF16 or AVX512BW"
        );
        true
    }

    const BF16: Compute = Compute::Bf16(Kernel::Avx512Bf16);

    /// Self- and cross-attention of head widths the GEMM's 32-wide blocks do not divide: odd,
    /// one partial column group, and more groups than one pass holds; keys not a multiple of 16
    /// or of 2; causal with more keys than queries.
    #[test]
    fn narrow_heads_compute_autocasts_rounding() {
        if skip_unless_available("narrow_heads_compute_autocasts_rounding") {
            return;
        }
        for (t, s, hd) in [
            (344, 344, 42),
            (24, 41, 42),
            (19, 19, 21),
            (33, 40, 80),
            (17, 50, 100),
        ] {
            let q = uniform(&[2, 3, t, hd], 1, V_MAX);
            let k = uniform(&[2, 3, s, hd], 2, V_MAX);
            let v = uniform(&[2, 3, s, hd], 3, V_MAX);
            for causal in [false, true] {
                assert_eq!(
                    super::super::attention::head_products(t, s, hd, BF16),
                    super::super::attention::HeadProducts::NarrowBf16
                );
                let scale = 1.0 / (hd as f64).sqrt();
                assert_rounded_alike(
                    &attention(&q, &k, &v, scale, causal, BF16).unwrap(),
                    &rounded_reference(&q, &k, &v, causal),
                    &attention(&q, &k, &v, scale, causal, Compute::F32).unwrap(),
                    &format!("t={t} s={s} hd={hd} causal={causal}"),
                );
            }
        }
    }

    /// The packed form (q|k|v side by side, heads read in place) writes what the split form
    /// does, head by head.
    #[test]
    fn packed_narrow_heads_match_split_heads() {
        if skip_unless_available("packed_narrow_heads_match_split_heads") {
            return;
        }
        let (b, t, heads, hd) = (2, 344, 8, 42);
        let qkv = uniform(&[b, t, 3 * heads * hd], 4, V_MAX);
        let [q, k, v] = split_qkv(&qkv, heads);
        for causal in [false, true] {
            let packed = packed_attention(&qkv, heads, causal, BF16)
                .unwrap()
                .unwrap();
            let reference = merge_heads(&rounded_reference(&q, &k, &v, causal));
            let f32 = packed_attention(&qkv, heads, causal, Compute::F32)
                .unwrap()
                .unwrap();
            assert_rounded_alike(
                &packed,
                &reference,
                &f32,
                &format!("packed, causal={causal}"),
            );
        }
    }
}
