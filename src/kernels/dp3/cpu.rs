//! The CPU twin of `shaders/dp3.wgsl`: the same program (module docs of [`super`]) with every
//! matrix product done by the `gemm` crate and rayon across cores.
//!
//! Parallelism: the point encoder runs one cloud per task; a convolution's product is split
//! by output channels; GroupNorm by groups. At batch 1 (eight columns: the horizon) the products
//! run instead on one thread through a narrow kernel, from weights packed once into panels of
//! eight rows ([`super::Panels`]): a pass then reads its 15 MB of weights front to back, once,
//! and splitting products of 0.1 ms across cores cost more in wake-ups than it saved.

use rayon::prelude::*;

use super::{
    ChunkInputs, Conv, ConvTranspose, Dense, Dp3Weights, Norm, PANEL_ROWS, Panels, ResBlock, Schedule, denoise_update,
    from_channel_major, mish, step_features, to_channel_major,
};

/// Points per tile on the CPU: large enough for the products to run at full speed, small
/// enough that the widest layer's tile (256 channels) stays in a core's L2 cache.
const CPU_POINT_TILE: usize = 256;

/// Products below this many multiply-adds run on one thread.
const PARALLEL_WORK: usize = 1 << 17;

/// Element-wise passes below this many values per task are not worth a thread (batch 1).
const SMALL_TASK: usize = 1 << 15;

/// The fewest chunks of `chunk` values a rayon task should take.
fn small_tasks(chunk: usize) -> usize {
    (SMALL_TASK / chunk.max(1)).max(1)
}

/// `c[m × n] (+)= a · b`: `a`'s element (i, p) at `a[i · a_rs + p · a_cs]`, `b` row-major
/// `[k, n]` with row stride `b_rs`, `c` row-major with row stride `c_rs`; with `accumulate`
/// the product is added to `c`. With `parallel` and enough work, split over rayon by columns
/// (each task packs only its part of `b`) or, when `c` is taller than wide, by rows.
#[allow(clippy::too_many_arguments)]
fn matmul(
    (m, n, k): (usize, usize, usize),
    a: &[f32],
    (a_rs, a_cs): (usize, usize),
    b: &[f32],
    b_rs: usize,
    c: &mut [f32],
    c_rs: usize,
    accumulate: bool,
    parallel: bool,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c.chunks_mut(c_rs).take(m).for_each(|row| row[..n].fill(0.0));
        }
        return;
    }
    // Bounds the raw-pointer product below reads and writes.
    assert!(a.len() > (m - 1) * a_rs + (k - 1) * a_cs, "matmul: lhs too short");
    assert!(b.len() >= (k - 1) * b_rs + n, "matmul: rhs too short");
    assert!(c.len() >= (m - 1) * c_rs + n, "matmul: dst too short");
    let threads = rayon::current_num_threads();
    let parallel = parallel && threads > 1 && m * n * k >= PARALLEL_WORK;
    if !parallel {
        // SAFETY: the asserts above bound every index of the whole product.
        unsafe { gemm_block(m, n, k, a.as_ptr(), (a_rs, a_cs), b.as_ptr(), b_rs, c.as_mut_ptr(), c_rs, accumulate) };
        return;
    }
    if n >= m {
        // Columns per task: each task packs only its own part of `b` (the activations, the
        // larger operand at batch sizes above a few rows).
        let per_task = n.div_ceil(threads).next_multiple_of(8).min(n);
        let (a_ptr, b_ptr, c_ptr) =
            (SendPtr(a.as_ptr() as *mut f32), SendPtr(b.as_ptr() as *mut f32), SendPtr(c.as_mut_ptr()));
        (0..n.div_ceil(per_task)).into_par_iter().for_each(|task| {
            let first = task * per_task;
            let columns = per_task.min(n - first);
            // SAFETY: in bounds by the asserts; the tasks write disjoint columns of `c`.
            unsafe {
                gemm_block(
                    m,
                    columns,
                    k,
                    a_ptr.get(),
                    (a_rs, a_cs),
                    b_ptr.get().add(first),
                    b_rs,
                    c_ptr.get().add(first),
                    c_rs,
                    accumulate,
                )
            };
        });
    } else {
        let per_task = m.div_ceil(threads);
        c[..(m - 1) * c_rs + n].par_chunks_mut(per_task * c_rs).enumerate().for_each(|(task, block)| {
            let first = task * per_task;
            // SAFETY: in bounds by the asserts; this task owns rows `first..` of `c`.
            unsafe {
                gemm_block(
                    per_task.min(m - first),
                    n,
                    k,
                    a.as_ptr().add(first * a_rs),
                    (a_rs, a_cs),
                    b.as_ptr(),
                    b_rs,
                    block.as_mut_ptr(),
                    c_rs,
                    accumulate,
                )
            };
        });
    }
}

/// Widest product the narrow kernel takes (columns: batch × time; 8 at batch 1).
const NARROW: usize = 8;

/// `c[m × n] (+)= a · b` for `n ≤ NARROW` columns with `a` `[m × k]` packed in [`Panels`]:
/// vectors run along `c`'s rows, so every weight is loaded once, in order, and used for all `n`
/// columns. AVX2 + FMA where the CPU has them, else scalar loops.
///
/// One thread: at batch 1 a U-Net pass is a chain of some thirty products of 0.1 ms or less, and
/// waking a second worker for each cost more than it saved (measured: a chunk's best time 14.1
/// ms on one thread against 14.8–22.5 ms split across two, in the same runs).
fn narrow_matmul(n: usize, a: &Panels, b: &[f32], b_rs: usize, c: &mut [f32], c_rs: usize, accumulate: bool) {
    let (m, k) = (a.rows, a.depth);
    assert!(n <= NARROW && m > 0 && k > 0);
    assert!(a.data.len() >= m.div_ceil(PANEL_ROWS) * k * PANEL_ROWS);
    assert!(b.len() >= (k - 1) * b_rs + n && c.len() >= (m - 1) * c_rs + n);
    #[cfg(target_arch = "x86_64")]
    if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
        let panels = &a.data;
        // SAFETY: the features the functions are compiled for are present.
        unsafe {
            match n {
                1 => narrow_avx2::<4, 1>(m, n, k, panels, b, b_rs, c, c_rs, accumulate),
                2 => narrow_avx2::<4, 2>(m, n, k, panels, b, b_rs, c, c_rs, accumulate),
                3 | 4 => narrow_avx2::<2, 4>(m, n, k, panels, b, b_rs, c, c_rs, accumulate),
                _ => narrow_avx2::<1, 8>(m, n, k, panels, b, b_rs, c, c_rs, accumulate),
            }
        }
        return;
    }
    narrow_scalar(n, a, b, b_rs, c, c_rs, accumulate);
}

/// [`narrow_matmul`] without vector instructions (CPUs without AVX2 and FMA).
fn narrow_scalar(n: usize, a: &Panels, b: &[f32], b_rs: usize, c: &mut [f32], c_rs: usize, accumulate: bool) {
    let k = a.depth;
    for i in 0..a.rows {
        let panel = &a.data[(i / PANEL_ROWS) * k * PANEL_ROWS..];
        for j in 0..n {
            let mut sum = 0.0f32;
            for p in 0..k {
                sum += panel[p * PANEL_ROWS + i % PANEL_ROWS] * b[p * b_rs + j];
            }
            let out = &mut c[i * c_rs + j];
            *out = if accumulate { *out + sum } else { sum };
        }
    }
}

/// `BLOCKS` panels (eight rows each) × `COLS` columns in registers (`BLOCKS · COLS` ≥ 4
/// accumulators, enough to hide the multiply-add latency). Panels are zero-padded, so loads
/// need no mask; rows past `m` are not stored; columns past `n` repeat column `n − 1` and are
/// not stored.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn narrow_avx2<const BLOCKS: usize, const COLS: usize>(
    m: usize,
    n: usize,
    k: usize,
    panels: &[f32],
    b: &[f32],
    b_rs: usize,
    c: &mut [f32],
    c_rs: usize,
    accumulate: bool,
) {
    use std::arch::x86_64::*;
    let panel_count = m.div_ceil(PANEL_ROWS);
    assert!(n <= COLS && panels.len() >= panel_count * k * PANEL_ROWS && b.len() >= (k - 1) * b_rs + n);
    assert!(c.len() >= (m - 1) * c_rs + n);
    let column: [usize; COLS] = std::array::from_fn(|j| j.min(n - 1));
    let panel_len = k * PANEL_ROWS;
    // SAFETY: AVX2 is enabled here; loads touch panels below `panel_count` (a block's panels past
    // it are clamped to the last one and not stored), scalar loads columns below `n`, stores
    // rows below `m` and columns below `n`: in bounds by the asserts.
    unsafe {
        let b = b.as_ptr();
        for first_panel in (0..panel_count).step_by(BLOCKS) {
            let starts: [*const f32; BLOCKS] =
                std::array::from_fn(|blk| panels.as_ptr().add((first_panel + blk).min(panel_count - 1) * panel_len));
            let mut acc = [[_mm256_setzero_ps(); COLS]; BLOCKS];
            for p in 0..k {
                let weights: [__m256; BLOCKS] =
                    std::array::from_fn(|blk| _mm256_loadu_ps(starts[blk].add(p * PANEL_ROWS)));
                let b_row = b.add(p * b_rs);
                for j in 0..COLS {
                    let value = _mm256_set1_ps(*b_row.add(column[j]));
                    for blk in 0..BLOCKS {
                        acc[blk][j] = _mm256_fmadd_ps(weights[blk], value, acc[blk][j]);
                    }
                }
            }
            for (blk, sums) in acc.iter().enumerate() {
                for (j, sum) in sums.iter().enumerate().take(n) {
                    let mut lanes = [0.0f32; 8];
                    _mm256_storeu_ps(lanes.as_mut_ptr(), *sum);
                    for (l, value) in lanes.iter().enumerate() {
                        let i = (first_panel + blk) * PANEL_ROWS + l;
                        if i < m {
                            let out = &mut c[i * c_rs + j];
                            *out = if accumulate { *out + value } else { *value };
                        }
                    }
                }
            }
        }
    }
}

/// A raw pointer shared by the tasks of one product, each touching its own part.
#[derive(Clone, Copy)]
struct SendPtr(*mut f32);
// SAFETY: only used for disjoint writes (and shared reads) within one `matmul` call.
unsafe impl Send for SendPtr {}
unsafe impl Sync for SendPtr {}

impl SendPtr {
    fn get(self) -> *mut f32 {
        self.0
    }
}

/// One single-threaded product on raw pointers (see [`matmul`] for the layouts).
///
/// # Safety
/// Every element of the `m × k` lhs, the `k × n` rhs and the `m × n` dst must be in bounds, and
/// no other thread may write the dst's elements meanwhile.
#[allow(clippy::too_many_arguments)]
unsafe fn gemm_block(
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    (a_rs, a_cs): (usize, usize),
    b: *const f32,
    b_rs: usize,
    c: *mut f32,
    c_rs: usize,
    accumulate: bool,
) {
    // SAFETY: as the caller promises.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            c,
            1,
            c_rs as isize,
            accumulate,
            a,
            a_cs as isize,
            a_rs as isize,
            b,
            1,
            b_rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// `rows` × `dense.output`: every row of `x` (`rows × dense.input`) through `dense`.
fn linear(dense: &Dense, x: &[f32], rows: usize, out: &mut Vec<f32>, parallel: bool) {
    out.clear();
    for _ in 0..rows {
        out.extend_from_slice(&dense.bias);
    }
    let shape = (rows, dense.output, dense.input);
    matmul(shape, x, (dense.input, 1), &dense.weight, dense.output, out, dense.output, true, parallel);
}

/// LayerNorm of every row of `x` (rows of `norm.gamma.len()`), then ReLU when `relu`.
fn layer_norm(norm: &Norm, x: &mut [f32], relu: bool) {
    let width = norm.gamma.len();
    for row in x.chunks_mut(width) {
        let mean = row.iter().sum::<f32>() / width as f32;
        let variance = row.iter().map(|v| (v - mean) * (v - mean)).sum::<f32>() / width as f32;
        let inverse = 1.0 / (variance + norm.epsilon).sqrt();
        for ((v, g), b) in row.iter_mut().zip(&norm.gamma).zip(&norm.beta) {
            let y = (*v - mean) * inverse * g + b;
            *v = if relu { y.max(0.0) } else { y };
        }
    }
}

/// Scratch of one encoder task.
#[derive(Default)]
struct EncoderScratch {
    a: Vec<f32>,
    b: Vec<f32>,
}

/// One cloud (`points × 3`) through the per-point layers and the max-pool, then the projection
/// and its LayerNorm: the cloud's point feature.
fn encode_cloud(weights: &Dp3Weights, cloud: &[f32], scratch: &mut EncoderScratch) -> Vec<f32> {
    let encoder = &weights.encoder;
    let widest = encoder.point_layers.last().map_or(3, |(d, _)| d.output);
    let mut pooled = vec![f32::NEG_INFINITY; widest];
    for tile in cloud.chunks(3 * CPU_POINT_TILE) {
        let rows = tile.len() / 3;
        scratch.a.clear();
        scratch.a.extend_from_slice(tile);
        for (dense, norm) in &encoder.point_layers {
            linear(dense, &scratch.a, rows, &mut scratch.b, false);
            layer_norm(norm, &mut scratch.b, true);
            std::mem::swap(&mut scratch.a, &mut scratch.b);
        }
        for row in scratch.a.chunks(widest) {
            for (p, v) in pooled.iter_mut().zip(row) {
                *p = p.max(*v);
            }
        }
    }
    let mut feature = Vec::new();
    linear(&encoder.projection.0, &pooled, 1, &mut feature, false);
    layer_norm(&encoder.projection.1, &mut feature, false);
    feature
}

/// The global condition `[B, n_obs · (feature + feature)]` (see [`super::encode_cpu`]).
pub fn encode(weights: &Dp3Weights, inputs: &ChunkInputs) -> Vec<f32> {
    let encoder = &weights.encoder;
    let steps = weights.n_obs_steps;
    let clouds = inputs.batch * steps;
    let cloud_len = inputs.points * 3;
    let point_features: Vec<Vec<f32>> = (0..clouds)
        .into_par_iter()
        .map_init(EncoderScratch::default, |scratch, c| {
            encode_cloud(weights, &inputs.clouds[c * cloud_len..(c + 1) * cloud_len], scratch)
        })
        .collect();
    let (mut hidden, mut state_features) = (Vec::new(), Vec::new());
    linear(&encoder.state_in, inputs.states, clouds, &mut hidden, true);
    hidden.iter_mut().for_each(|v| *v = v.max(0.0));
    linear(&encoder.state_out, &hidden, clouds, &mut state_features, true);
    debug_assert_eq!(state_features.len(), clouds * encoder.state_out.output);
    let state_width = encoder.state_out.output;
    let mut global = Vec::with_capacity(clouds * weights.step_feature());
    for (c, point) in point_features.iter().enumerate() {
        global.extend_from_slice(point);
        global.extend_from_slice(&state_features[c * state_width..(c + 1) * state_width]);
    }
    global
}

/// A convolution over channel-major activations `x` `[C_in][B · t_in]`; returns the output
/// `[C_out][B · t_out]` and `t_out`. `col` is the unrolled input's scratch.
fn conv(conv: &Conv, x: &[f32], batch: usize, t_in: usize, col: &mut Vec<f32>) -> (Vec<f32>, usize) {
    let t_out = conv.out_length(t_in);
    let (n_in, n) = (batch * t_in, batch * t_out);
    let mut out = Vec::with_capacity(conv.output * n);
    for &b in &conv.bias {
        out.extend(std::iter::repeat_n(b, n));
    }
    let k = conv.input * conv.kernel;
    if conv.kernel == 1 && conv.stride == 1 && conv.padding == 0 {
        if n <= NARROW {
            narrow_matmul(n, conv.panels(), x, n_in, &mut out, n, true);
        } else {
            matmul((conv.output, n, conv.input), &conv.weight, (k, 1), x, n_in, &mut out, n, true, true);
        }
        return (out, t_out);
    }
    // Unrolled input: row (ci, j), column (b, t) holds x[ci][b, t · stride + j − padding] or 0.
    col.clear();
    col.resize(k * n, 0.0);
    col.par_chunks_mut(conv.kernel * n).with_min_len(small_tasks(conv.kernel * n)).enumerate().for_each(
        |(ci, rows)| {
            let channel = &x[ci * n_in..(ci + 1) * n_in];
            for j in 0..conv.kernel {
                let row = &mut rows[j * n..(j + 1) * n];
                if conv.stride == 1 {
                    // The whole row shifted by j − padding, then the positions whose source lies in
                    // a neighbouring row of the batch (or outside) zeroed: padding.
                    let shift = j as isize - conv.padding as isize;
                    let (from, to, len) = if shift >= 0 {
                        (shift as usize, 0, n - shift as usize)
                    } else {
                        (0, (-shift) as usize, n - (-shift) as usize)
                    };
                    row[to..to + len].copy_from_slice(&channel[from..from + len]);
                    for b in 0..batch {
                        let sample = &mut row[b * t_out..(b + 1) * t_out];
                        if shift > 0 {
                            let keep = t_out.saturating_sub(shift as usize);
                            sample[keep..].fill(0.0);
                        } else if shift < 0 {
                            let cut = ((-shift) as usize).min(t_out);
                            sample[..cut].fill(0.0);
                        }
                    }
                    continue;
                }
                // Output positions whose source is inside the sequence: t · stride + j − padding in
                // [0, t_in); the rest stay zero (padding).
                let first = conv.padding.saturating_sub(j).div_ceil(conv.stride);
                let end = ((t_in + conv.padding).saturating_sub(j)).div_ceil(conv.stride).min(t_out);
                for b in 0..batch {
                    let (out_row, in_row) = (&mut row[b * t_out..(b + 1) * t_out], &channel[b * t_in..(b + 1) * t_in]);
                    for t in first..end {
                        out_row[t] = in_row[t * conv.stride + j - conv.padding];
                    }
                }
            }
        },
    );
    if n <= NARROW {
        narrow_matmul(n, conv.panels(), col, n, &mut out, n, true);
    } else {
        matmul((conv.output, n, k), &conv.weight, (k, 1), col, n, &mut out, n, true, true);
    }
    (out, t_out)
}

/// A transposed convolution over `[C_in][B · t_in]`: every tap's contribution as one product
/// `z[(co, j)][(b, t)] = Σ_ci w[ci][co][j] · x[ci][(b, t)]`, then each summed into output
/// position `t · stride − padding + j`.
fn conv_transpose(conv: &ConvTranspose, x: &[f32], batch: usize, t_in: usize, z: &mut Vec<f32>) -> (Vec<f32>, usize) {
    let t_out = conv.out_length(t_in);
    let (n_in, n) = (batch * t_in, batch * t_out);
    let taps = conv.output * conv.kernel;
    z.clear();
    z.resize(taps * n_in, 0.0);
    if n_in <= NARROW {
        narrow_matmul(n_in, conv.panels(), x, n_in, z, n_in, false);
    } else {
        matmul((taps, n_in, conv.input), &conv.weight, (1, taps), x, n_in, z, n_in, false, true);
    }
    let mut out = vec![0.0f32; conv.output * n];
    out.par_chunks_mut(n).with_min_len(small_tasks(n * conv.kernel)).enumerate().for_each(|(co, row)| {
        row.fill(conv.bias[co]);
        for j in 0..conv.kernel {
            let tap = &z[(co * conv.kernel + j) * n_in..(co * conv.kernel + j + 1) * n_in];
            for b in 0..batch {
                for t in 0..t_in {
                    let target = (t * conv.stride + j) as isize - conv.padding as isize;
                    if target >= 0 && (target as usize) < t_out {
                        row[b * t_out + target as usize] += tap[b * t_in + t];
                    }
                }
            }
        }
    });
    (out, t_out)
}

/// What follows GroupNorm → Mish in a block.
#[derive(Clone, Copy)]
enum Epilogue<'a> {
    None,
    /// `y = scale · y + bias`, per row `[scale (C), bias (C)]`.
    Film(&'a [f32]),
    /// `y += skip` (same layout).
    Residual(&'a [f32]),
}

/// GroupNorm over `[C][B · t]` (per row of the batch, per group: its channels × t), then Mish,
/// then the epilogue, in place.
fn group_norm_mish(norm: &Norm, groups: usize, h: &mut [f32], batch: usize, t: usize, epilogue: Epilogue) {
    let channels = norm.gamma.len();
    let per_group = channels / groups;
    let n = batch * t;
    let count = (per_group * t) as f32;
    h.par_chunks_mut(per_group * n).with_min_len(small_tasks(8 * per_group * n)).enumerate().for_each(|(g, rows)| {
        // Per batch row: the group's mean, then its inverse standard deviation (two passes, as
        // burn computes the variance), channel rows read whole.
        let mut mean = vec![0.0f32; batch];
        for row in rows.chunks(n) {
            for (m, sample) in mean.iter_mut().zip(row.chunks(t)) {
                *m += sample.iter().sum::<f32>();
            }
        }
        mean.iter_mut().for_each(|m| *m /= count);
        let mut inverse = vec![0.0f32; batch];
        for row in rows.chunks(n) {
            for ((v, sample), m) in inverse.iter_mut().zip(row.chunks(t)).zip(&mean) {
                *v += sample.iter().map(|x| (x - m) * (x - m)).sum::<f32>();
            }
        }
        inverse.iter_mut().for_each(|v| *v = 1.0 / (*v / count + norm.epsilon).sqrt());
        for (c, row) in rows.chunks_mut(n).enumerate() {
            let channel = g * per_group + c;
            let (gamma, beta) = (norm.gamma[channel], norm.beta[channel]);
            for (b, sample) in row.chunks_mut(t).enumerate() {
                let (m, s) = (mean[b], inverse[b] * gamma);
                match epilogue {
                    Epilogue::None => sample.iter_mut().for_each(|v| *v = mish((*v - m) * s + beta)),
                    Epilogue::Film(film) => {
                        let (scale, shift) =
                            (film[b * 2 * channels + channel], film[b * 2 * channels + channels + channel]);
                        sample.iter_mut().for_each(|v| *v = scale * mish((*v - m) * s + beta) + shift);
                    }
                    Epilogue::Residual(skip) => {
                        let skip = &skip[channel * n + b * t..channel * n + (b + 1) * t];
                        sample.iter_mut().zip(skip).for_each(|(v, k)| *v = mish((*v - m) * s + beta) + k);
                    }
                }
            }
        }
    });
}

/// The U-Net's FiLM parameters of one DDIM step: per block `[B][scale (C), bias (C)]`, the
/// chunk's global part plus the step's part.
struct Films {
    /// Per block, `[B][2C]`: bias + `Mish(global) · W[step_embedding..]`.
    global: Vec<Vec<f32>>,
}

impl Films {
    fn new(weights: &Dp3Weights, global_condition: &[f32], batch: usize) -> Films {
        let width = weights.global_condition();
        let activated: Vec<f32> = global_condition.iter().map(|v| mish(*v)).collect();
        let global = weights
            .blocks()
            .map(|block| {
                let film = &block.film;
                let mut out = Vec::with_capacity(batch * film.output);
                for _ in 0..batch {
                    out.extend_from_slice(&film.bias);
                }
                let global_rows = &film.weight[weights.step_embedding * film.output..];
                matmul(
                    (batch, film.output, width),
                    &activated,
                    (width, 1),
                    global_rows,
                    film.output,
                    &mut out,
                    film.output,
                    true,
                    true,
                );
                out
            })
            .collect();
        Films { global }
    }

    /// Every block's `[B][2C]` at diffusion step `t`.
    fn at_step(&self, weights: &Dp3Weights, t: usize) -> Vec<Vec<f32>> {
        let parts = step_parts(weights, t);
        let mut column = 0;
        self.global
            .iter()
            .cloned()
            .zip(weights.blocks())
            .map(|(mut out, block)| {
                let width = block.film.output;
                let part = &parts[column..column + width];
                column += width;
                for row in out.chunks_mut(width) {
                    row.iter_mut().zip(part).for_each(|(v, p)| *v += p);
                }
                out
            })
            .collect()
    }
}

/// The step's part of every block's FiLM, blocks side by side (`Σ 2C` values), made once per
/// timestep:
/// `Mish(step feature) · W[..step_embedding]` with the step feature the embedding MLP's output
/// for diffusion step `t`. The same for every row of a batch.
pub(super) fn step_parts(weights: &Dp3Weights, t: usize) -> std::sync::Arc<Vec<f32>> {
    weights.step_parts.get_or_make(t, || make_step_parts(weights, t))
}

fn make_step_parts(weights: &Dp3Weights, t: usize) -> Vec<f32> {
    let embedding = step_features(t, weights.step_embedding);
    let mut hidden = Vec::new();
    linear(&weights.step_in, &embedding, 1, &mut hidden, false);
    hidden.iter_mut().for_each(|v| *v = mish(*v));
    let mut step = Vec::new();
    linear(&weights.step_out, &hidden, 1, &mut step, false);
    step.iter_mut().for_each(|v| *v = mish(*v));
    let mut parts = Vec::new();
    for block in weights.blocks() {
        let film = &block.film;
        let mut part = vec![0.0f32; film.output];
        let shape = (1, film.output, weights.step_embedding);
        matmul(
            shape,
            &step,
            (weights.step_embedding, 1),
            &film.weight,
            film.output,
            &mut part,
            film.output,
            false,
            false,
        );
        parts.extend(part);
    }
    parts
}

/// One residual block over `[C_in][B · t]`.
fn res_block(
    weights: &Dp3Weights,
    block: &ResBlock,
    x: &[f32],
    batch: usize,
    t: usize,
    film: &[f32],
    col: &mut Vec<f32>,
) -> Vec<f32> {
    let (mut h, _) = conv(&block.first, x, batch, t, col);
    group_norm_mish(&block.first_norm, weights.groups, &mut h, batch, t, Epilogue::Film(film));
    let (mut out, _) = conv(&block.second, &h, batch, t, col);
    let skip = match &block.residual {
        Some(residual) => conv(residual, x, batch, t, col).0,
        None => x.to_vec(),
    };
    group_norm_mish(&block.second_norm, weights.groups, &mut out, batch, t, Epilogue::Residual(&skip));
    out
}

/// The U-Net's clean-sample prediction, channel-major `[A][B · horizon]` in and out.
fn unet(weights: &Dp3Weights, sample: &[f32], batch: usize, horizon: usize, films: &[Vec<f32>]) -> Vec<f32> {
    let mut col = Vec::new();
    let mut film = films.iter();
    let mut x = sample.to_vec();
    let mut t = horizon;
    let mut skips = Vec::with_capacity(weights.down.len());
    for (blocks, downsample) in &weights.down {
        for block in blocks {
            x = res_block(weights, block, &x, batch, t, film.next().expect("one film per block"), &mut col);
        }
        skips.push(x.clone());
        if let Some(downsample) = downsample {
            (x, t) = conv(downsample, &x, batch, t, &mut col);
        }
    }
    for block in &weights.middle {
        x = res_block(weights, block, &x, batch, t, film.next().expect("one film per block"), &mut col);
    }
    for (blocks, upsample) in &weights.up {
        // Channel-major: joining the skip's channels after x's is appending its rows.
        x.extend_from_slice(&skips.pop().expect("one skip per decoder level"));
        for block in blocks {
            x = res_block(weights, block, &x, batch, t, film.next().expect("one film per block"), &mut col);
        }
        (x, t) = conv_transpose(upsample, &x, batch, t, &mut col);
    }
    let (conv_last, norm_last) = &weights.last_block;
    let (mut h, _) = conv(conv_last, &x, batch, t, &mut col);
    group_norm_mish(norm_last, weights.groups, &mut h, batch, t, Epilogue::None);
    conv(&weights.last, &h, batch, t, &mut col).0
}

/// The chunk (see [`super::predict`]); inputs already checked.
pub fn predict(weights: &Dp3Weights, schedule: &Schedule, inputs: &ChunkInputs) -> Vec<f32> {
    let (batch, horizon, a) = (inputs.batch, inputs.horizon, weights.action_dim);
    let global = encode(weights, inputs);
    let films = Films::new(weights, &global, batch);
    // The sample stays channel-major through the steps, as on the GPU (the DDIM update is
    // element by element, so the layout does not matter to it).
    let mut sample = to_channel_major(inputs.noise, a);
    for step in &schedule.steps {
        let clean = unet(weights, &sample, batch, horizon, &films.at_step(weights, step.timestep));
        denoise_update(step, schedule.clip_sample, &clean, &mut sample);
    }
    from_channel_major(&sample, a)
}

#[cfg(test)]
mod narrow_tests {
    use super::*;

    /// Every column count and a row count off the panel size, with a stride wider than the
    /// columns: the packed products (vector and scalar) equal the plain sum, and `accumulate`
    /// adds to what `c` held.
    #[test]
    fn packed_products_match_the_plain_sum() {
        let mut rng = crate::rng::Rng::new(5);
        for (m, k) in [(1usize, 3usize), (7, 10), (8, 1), (13, 40), (40, 17)] {
            let a: Vec<f32> = (0..m * k).map(|_| rng.uniform(-1.0, 1.0)).collect();
            let panels = Panels::pack(m, k, |i, p| a[i * k + p]);
            for n in 1..=NARROW {
                let (b_rs, c_rs) = (n + 3, n + 2);
                let b: Vec<f32> = (0..k * b_rs).map(|_| rng.uniform(-1.0, 1.0)).collect();
                let start: Vec<f32> = (0..m * c_rs).map(|_| rng.uniform(-1.0, 1.0)).collect();
                let plain = |i: usize, j: usize| (0..k).map(|p| a[i * k + p] * b[p * b_rs + j]).sum::<f32>();
                for accumulate in [false, true] {
                    let (mut vector, mut scalar) = (start.clone(), start.clone());
                    narrow_matmul(n, &panels, &b, b_rs, &mut vector, c_rs, accumulate);
                    narrow_scalar(n, &panels, &b, b_rs, &mut scalar, c_rs, accumulate);
                    for i in 0..m {
                        for j in 0..c_rs {
                            let at = i * c_rs + j;
                            let expected = match (j < n, accumulate) {
                                (false, _) => start[at],
                                (true, false) => plain(i, j),
                                (true, true) => start[at] + plain(i, j),
                            };
                            for got in [vector[at], scalar[at]] {
                                assert!(
                                    (got - expected).abs() < 1e-5,
                                    "m {m} k {k} n {n} ({i}, {j}): {got} vs {expected}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
