//! The GPU side of DP3's inference: the weights packed once into one storage buffer, a chunk
//! planned into one arena and one submission (`shaders/dp3.wgsl` explains the program).

use std::num::NonZeroU64;
use std::sync::Arc;

use wgpu::util::DeviceExt;

use super::{ChunkInputs, Conv, ConvTranspose, Dp3Weights, MAX_POINT_WIDTH, Norm, ResBlock, Schedule, cpu};
use crate::error::{Error, Result};
use crate::gpu::buffers::{self, check_binding, storage_from_slice, storage_output};
use crate::gpu::dispatch::{self, Dispatch};
use crate::gpu::{GpuContext, ShaderSource};

/// `shaders/dp3.wgsl`, compiled into the binary.
pub const SHADER: ShaderSource = ShaderSource { name: "dp3.wgsl", wgsl: include_str!("../../../shaders/dp3.wgsl") };

/// Invocations per workgroup of the element-wise entry points. Mirrors `WORKGROUP_SIZE` in the
/// shader.
pub const WORKGROUP_SIZE: u32 = 64;

const KERNEL: &str = "dp3::predict";

/// Mirrors WGSL `Op` (public for the layout test): one dispatch's sizes and offsets (field
/// meanings per entry point in the shader).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, bytemuck::Pod, bytemuck::Zeroable)]
pub struct Op {
    batch: u32,
    c_in: u32,
    c_out: u32,
    kernel: u32,
    stride: u32,
    padding: u32,
    t_in: u32,
    t_out: u32,
    in_offset: u32,
    in_split: u32,
    in_offset_b: u32,
    out_offset: u32,
    weight_offset: u32,
    bias_offset: u32,
    aux_offset: u32,
    mode: u32,
    aux2_offset: u32,
    groups: u32,
    count: u32,
    points: u32,
}

/// Where a layer's weight and bias (or a norm's gamma and beta) start in the packed weights.
#[derive(Clone, Copy, Debug)]
struct At {
    weight: u32,
    bias: u32,
}

/// A residual block's offsets, and where its FiLM columns start.
#[derive(Clone, Debug)]
struct BlockAt {
    first: At,
    first_norm: At,
    second: At,
    second_norm: At,
    residual: Option<At>,
    film_column: u32,
}

/// Every weight in one `f32` array, and where each piece is.
struct Packed {
    values: Vec<f32>,
}

impl Packed {
    fn push(&mut self, values: &[f32]) -> Result<u32> {
        let at = u32::try_from(self.values.len()).map_err(|_| too_large("DP3 weights", self.values.len()))?;
        self.values.extend_from_slice(values);
        Ok(at)
    }

    fn pair(&mut self, weight: &[f32], bias: &[f32]) -> Result<At> {
        Ok(At { weight: self.push(weight)?, bias: self.push(bias)? })
    }

    fn norm(&mut self, norm: &Norm) -> Result<At> {
        self.pair(&norm.gamma, &norm.beta)
    }
}

fn too_large(what: &str, requested: usize) -> Error {
    Error::LimitExceeded {
        what: what.into(),
        limit: "u32 index",
        requested: requested as u64,
        max: u64::from(u32::MAX),
    }
}

/// A network's weights on one GPU, ready to predict chunks of any batch.
pub struct Dp3Gpu {
    ctx: Arc<GpuContext>,
    weights: Dp3Weights,
    buffer: wgpu::Buffer,
    encoder_table: u32,
    film: At,
    film_columns: u32,
    blocks: Vec<BlockAt>,
    downsample: Vec<Option<At>>,
    upsample: Vec<At>,
    last_block: (At, At),
    last: At,
}

/// An activation source of a convolution: `channels` channels, the first `split` at `offset`,
/// the rest at `offset_b` (a skip joined without copying).
#[derive(Clone, Copy, Debug)]
struct Source {
    offset: u32,
    split: u32,
    offset_b: u32,
    channels: u32,
}

impl Source {
    fn whole(offset: u32, channels: usize) -> Source {
        Source { offset, split: channels as u32, offset_b: 0, channels: channels as u32 }
    }
}

/// A chunk's program: the arena's size and initial values, and every dispatch's entry and op.
struct Program {
    arena: Vec<f32>,
    prepare: Vec<(&'static str, Op)>,
    step: Vec<(&'static str, Op)>,
    sample: u32,
}

impl Dp3Gpu {
    /// Packs `weights` and uploads them to `ctx`. Errors: a point layer wider than the
    /// shader's workgroup memory holds ([`MAX_POINT_WIDTH`]), weights over one storage binding.
    pub fn new(ctx: &Arc<GpuContext>, weights: &Dp3Weights) -> Result<Dp3Gpu> {
        let encoder = &weights.encoder;
        if encoder.point_layers.is_empty() {
            return Err(Error::InvalidValue {
                what: "DP3 encoder on the GPU".into(),
                problem: "no per-point layers".into(),
            });
        }
        let mut widths = encoder.point_layers.iter().map(|(d, _)| d.output).chain([
            encoder.projection.0.output,
            encoder.state_in.output,
            encoder.state_out.output,
        ]);
        if let Some(w) = widths.find(|w| *w > MAX_POINT_WIDTH) {
            return Err(Error::InvalidValue {
                what: "DP3 encoder on the GPU".into(),
                problem: format!("a layer of {w} channels; the shader holds at most {MAX_POINT_WIDTH}"),
            });
        }
        let mut packed = Packed { values: Vec::new() };
        // The encoder's table, then its weights (the table's entries are offsets into them).
        let table_len = 1 + 6 * encoder.point_layers.len() + 6 + 4 + 4;
        let encoder_table = packed.push(&vec![0.0; table_len])?;
        let mut table: Vec<u32> = vec![encoder.projection.1.epsilon.to_bits()];
        for (dense, norm) in encoder.point_layers.iter().chain([&encoder.projection]) {
            let linear = packed.pair(&dense.weight, &dense.bias)?;
            let norm = packed.norm(norm)?;
            table.extend([dense.input as u32, dense.output as u32, linear.weight, linear.bias, norm.weight, norm.bias]);
        }
        for dense in [&encoder.state_in, &encoder.state_out] {
            let linear = packed.pair(&dense.weight, &dense.bias)?;
            table.extend([dense.input as u32, dense.output as u32, linear.weight, linear.bias]);
        }
        debug_assert_eq!(table.len(), table_len);
        for (i, entry) in table.iter().enumerate() {
            packed.values[encoder_table as usize + i] = f32::from_bits(*entry);
        }
        // FiLM's global rows of every block side by side: [global width, Σ 2C].
        let blocks: Vec<&ResBlock> = weights.blocks().collect();
        let columns: usize = blocks.iter().map(|b| b.film.output).sum();
        let global = weights.global_condition();
        let mut film_weight = vec![0.0f32; global * columns];
        let mut film_bias = Vec::with_capacity(columns);
        let mut column = 0;
        let mut block_columns = Vec::with_capacity(blocks.len());
        for block in &blocks {
            let film = &block.film;
            let rows = &film.weight[weights.step_embedding * film.output..];
            for i in 0..global {
                film_weight[i * columns + column..i * columns + column + film.output]
                    .copy_from_slice(&rows[i * film.output..(i + 1) * film.output]);
            }
            film_bias.extend_from_slice(&film.bias);
            block_columns.push(column as u32);
            column += film.output;
        }
        let film = packed.pair(&film_weight, &film_bias)?;
        let conv = |packed: &mut Packed, c: &Conv| packed.pair(&c.weight, &c.bias);
        let mut block_at = Vec::with_capacity(blocks.len());
        for (block, &film_column) in blocks.iter().zip(&block_columns) {
            block_at.push(BlockAt {
                first: conv(&mut packed, &block.first)?,
                first_norm: packed.norm(&block.first_norm)?,
                second: conv(&mut packed, &block.second)?,
                second_norm: packed.norm(&block.second_norm)?,
                residual: block.residual.as_ref().map(|r| conv(&mut packed, r)).transpose()?,
                film_column,
            });
        }
        let downsample = weights
            .down
            .iter()
            .map(|(_, d)| d.as_ref().map(|d| conv(&mut packed, d)).transpose())
            .collect::<Result<_>>()?;
        let transpose = |packed: &mut Packed, c: &ConvTranspose| packed.pair(&c.weight, &c.bias);
        let upsample = weights.up.iter().map(|(_, u)| transpose(&mut packed, u)).collect::<Result<_>>()?;
        let last_block = (conv(&mut packed, &weights.last_block.0)?, packed.norm(&weights.last_block.1)?);
        let last = conv(&mut packed, &weights.last)?;
        let buffer = storage_from_slice(ctx, "DP3 weights", &packed.values)?;
        Ok(Dp3Gpu {
            ctx: ctx.clone(),
            weights: weights.clone(),
            buffer,
            encoder_table,
            film,
            film_columns: columns as u32,
            blocks: block_at,
            downsample,
            upsample,
            last_block,
            last,
        })
    }

    /// The network's weights.
    pub fn weights(&self) -> &Dp3Weights {
        &self.weights
    }

    /// Plans one chunk (module docs of [`super`]).
    fn program(&self, schedule: &Schedule, inputs: &ChunkInputs) -> Result<Program> {
        let w = &self.weights;
        let (batch, horizon, a) = (inputs.batch, inputs.horizon, w.action_dim);
        let steps = schedule.steps.len();
        let columns = self.film_columns as usize;
        let mut arena: Vec<f32> = vec![0.0; 4];
        let place = |arena: &mut Vec<f32>, values: &[f32]| -> Result<u32> {
            let at = u32::try_from(arena.len()).map_err(|_| too_large("DP3 arena", arena.len()))?;
            arena.extend_from_slice(values);
            Ok(at)
        };
        // DDIM coefficients per step, as `Ddim::step` takes them.
        let mut coefficients = Vec::with_capacity(4 * steps);
        for s in &schedule.steps {
            let values = [s.sqrt_alpha, s.sqrt_one_minus_alpha, s.sqrt_alpha_prev, s.sqrt_one_minus_alpha_prev];
            coefficients.extend(values.map(|v| v as f32));
        }
        let coefficients = place(&mut arena, &coefficients)?;
        let step_films: Vec<f32> =
            schedule.steps.iter().flat_map(|s| cpu::step_parts(w, s.timestep).to_vec()).collect();
        debug_assert_eq!(step_films.len(), steps * columns);
        let step_films = place(&mut arena, &step_films)?;
        let clouds = place(&mut arena, inputs.clouds)?;
        let states = place(&mut arena, inputs.states)?;
        let global = place(&mut arena, &vec![0.0; batch * w.global_condition()])?;
        let film_global = place(&mut arena, &vec![0.0; batch * columns])?;
        let n = batch * horizon;
        let sample = place(&mut arena, &super::to_channel_major(inputs.noise, a))?;

        let cloud_count = (batch * w.n_obs_steps) as u32;
        let prepare = vec![
            (
                "encode",
                Op {
                    c_in: w.encoder.point_layers.len() as u32,
                    in_offset: clouds,
                    in_offset_b: states,
                    out_offset: global,
                    weight_offset: self.encoder_table,
                    count: cloud_count,
                    points: inputs.points as u32,
                    ..Op::default()
                },
            ),
            (
                "film_global",
                Op {
                    batch: batch as u32,
                    c_in: w.global_condition() as u32,
                    c_out: self.film_columns,
                    in_offset: global,
                    out_offset: film_global,
                    weight_offset: self.film.weight,
                    bias_offset: self.film.bias,
                    ..Op::default()
                },
            ),
        ];

        let mut ops = Vec::new();
        let b = batch as u32;
        let alloc = |arena: &mut Vec<f32>, len: usize| place(arena, &vec![0.0; len]);
        // A convolution or transposed convolution: sizes (c_out, kernel, stride, padding), its
        // weights, its source, lengths in and out, its output.
        let layer_op = |(c_out, kernel, stride, padding): (usize, usize, usize, usize),
                        at: At,
                        x: Source,
                        (t_in, t_out): (usize, usize),
                        out: u32| Op {
            batch: b,
            c_in: x.channels,
            c_out: c_out as u32,
            kernel: kernel as u32,
            stride: stride as u32,
            padding: padding as u32,
            t_in: t_in as u32,
            t_out: t_out as u32,
            in_offset: x.offset,
            in_split: x.split,
            in_offset_b: x.offset_b,
            out_offset: out,
            weight_offset: at.weight,
            bias_offset: at.bias,
            ..Op::default()
        };
        let conv_op = |conv: &Conv, at: At, x: Source, t_in: usize, out: u32| {
            let sizes = (conv.output, conv.kernel, conv.stride, conv.padding);
            layer_op(sizes, at, x, (t_in, conv.out_length(t_in)), out)
        };
        let norm_op = |norm: &Norm, at: At, offset: u32, t: usize| Op {
            batch: b,
            c_out: norm.gamma.len() as u32,
            t_in: t as u32,
            in_offset: offset,
            weight_offset: at.weight,
            bias_offset: at.bias,
            groups: w.groups as u32,
            points: norm.epsilon.to_bits(),
            ..Op::default()
        };
        let mut block_index = 0usize;
        let mut res_block = |arena: &mut Vec<f32>,
                             ops: &mut Vec<(&'static str, Op)>,
                             block: &ResBlock,
                             x: Source,
                             t: usize|
         -> Result<Source> {
            let at = &self.blocks[block_index];
            block_index += 1;
            let c = block.first.output;
            let h = alloc(arena, c * batch * t)?;
            ops.push(("conv", conv_op(&block.first, at.first, x, t, h)));
            ops.push((
                "group_norm",
                Op {
                    mode: 1,
                    aux_offset: film_global + at.film_column,
                    aux2_offset: step_films + at.film_column,
                    count: self.film_columns,
                    ..norm_op(&block.first_norm, at.first_norm, h, t)
                },
            ));
            let out = alloc(arena, c * batch * t)?;
            ops.push(("conv", conv_op(&block.second, at.second, Source::whole(h, c), t, out)));
            let skip = match (&block.residual, at.residual) {
                (Some(residual), Some(residual_at)) => {
                    let r = alloc(arena, c * batch * t)?;
                    ops.push(("conv", conv_op(residual, residual_at, x, t, r)));
                    r
                }
                _ => {
                    debug_assert_eq!(x.split, x.channels, "an identity skip reads one source");
                    x.offset
                }
            };
            ops.push((
                "group_norm",
                Op { mode: 2, aux_offset: skip, ..norm_op(&block.second_norm, at.second_norm, out, t) },
            ));
            Ok(Source::whole(out, c))
        };
        let mut x = Source::whole(sample, a);
        let mut t = horizon;
        let mut skips = Vec::new();
        for ((blocks, downsample), down_at) in w.down.iter().zip(&self.downsample) {
            for block in blocks {
                x = res_block(&mut arena, &mut ops, block, x, t)?;
            }
            skips.push(x);
            if let (Some(conv), Some(at)) = (downsample, down_at) {
                let out = alloc(&mut arena, conv.output * batch * conv.out_length(t))?;
                ops.push(("conv", conv_op(conv, *at, x, t, out)));
                x = Source::whole(out, conv.output);
                t = conv.out_length(t);
            }
        }
        for block in &w.middle {
            x = res_block(&mut arena, &mut ops, block, x, t)?;
        }
        for ((blocks, upsample), at) in w.up.iter().zip(&self.upsample) {
            let skip = skips.pop().expect("one skip per decoder level");
            x = Source {
                offset: x.offset,
                split: x.channels,
                offset_b: skip.offset,
                channels: x.channels + skip.channels,
            };
            for block in blocks {
                x = res_block(&mut arena, &mut ops, block, x, t)?;
            }
            let t_out = upsample.out_length(t);
            let out = alloc(&mut arena, upsample.output * batch * t_out)?;
            let sizes = (upsample.output, upsample.kernel, upsample.stride, upsample.padding);
            ops.push(("conv", Op { mode: 1, ..layer_op(sizes, *at, x, (t, t_out), out) }));
            x = Source::whole(out, upsample.output);
            t = t_out;
        }
        let (last_conv, last_norm) = &w.last_block;
        let h = alloc(&mut arena, last_conv.output * batch * t)?;
        ops.push(("conv", conv_op(last_conv, self.last_block.0, x, t, h)));
        ops.push(("group_norm", norm_op(last_norm, self.last_block.1, h, t)));
        let predicted = alloc(&mut arena, a * n)?;
        ops.push(("conv", conv_op(&w.last, self.last, Source::whole(h, last_conv.output), t, predicted)));
        ops.push((
            "ddim_step",
            Op {
                in_offset: predicted,
                out_offset: sample,
                aux_offset: coefficients,
                mode: u32::from(schedule.clip_sample),
                count: (a * n) as u32,
                ..Op::default()
            },
        ));
        ops.push(("advance", Op::default()));
        Ok(Program { arena, prepare, step: ops, sample })
    }

    /// The chunk of `inputs` (checked by [`super::predict`]): one submission, then the sample
    /// read back.
    pub fn predict(&self, schedule: &Schedule, inputs: &ChunkInputs) -> Result<Vec<f32>> {
        let ctx = &self.ctx;
        let program = self.program(schedule, inputs)?;
        let arena_bytes = 4 * program.arena.len() as u64;
        check_binding(ctx, "DP3 arena (split the batch)", arena_bytes)?;
        ctx.transfers.record_upload(arena_bytes);
        let arena = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("DP3 arena"),
            contents: bytemuck::cast_slice(&program.arena),
            usage: wgpu::BufferUsages::STORAGE | wgpu::BufferUsages::COPY_SRC | wgpu::BufferUsages::COPY_DST,
        });
        let stride = buffers::round_up(
            std::mem::size_of::<Op>() as u64,
            u64::from(ctx.limits.min_uniform_buffer_offset_alignment),
        );
        let all: Vec<&(&'static str, Op)> = program.prepare.iter().chain(&program.step).collect();
        let mut op_bytes = vec![0u8; stride as usize * all.len()];
        for (i, (_, op)) in all.iter().enumerate() {
            op_bytes[i * stride as usize..i * stride as usize + std::mem::size_of::<Op>()]
                .copy_from_slice(bytemuck::bytes_of(op));
        }
        ctx.transfers.record_upload(op_bytes.len() as u64);
        let op_buffer = ctx.device.create_buffer_init(&wgpu::util::BufferInitDescriptor {
            label: Some("DP3 ops"),
            contents: &op_bytes,
            usage: wgpu::BufferUsages::UNIFORM,
        });
        let op_size = NonZeroU64::new(std::mem::size_of::<Op>() as u64);
        let jobs: Vec<Dispatch> = all
            .iter()
            .enumerate()
            .map(|(i, &&(entry, op))| {
                let pipeline = ctx.pipeline(SHADER, entry)?;
                let op_binding = wgpu::BindingResource::Buffer(wgpu::BufferBinding {
                    buffer: &op_buffer,
                    offset: i as u64 * stride,
                    size: op_size,
                });
                let mut entries = vec![wgpu::BindGroupEntry { binding: 2, resource: arena.as_entire_binding() }];
                if entry != "advance" {
                    entries.push(wgpu::BindGroupEntry { binding: 0, resource: op_binding });
                }
                if !matches!(entry, "advance" | "ddim_step") {
                    entries.push(wgpu::BindGroupEntry { binding: 1, resource: self.buffer.as_entire_binding() });
                }
                let bind_group = ctx.device.create_bind_group(&wgpu::BindGroupDescriptor {
                    label: Some(entry),
                    layout: &pipeline.get_bind_group_layout(0),
                    entries: &entries,
                });
                let grid = match entry {
                    "encode" => buffers::workgroup_grid(op.count),
                    "advance" => [1, 1, 1],
                    _ => {
                        let invocations = match entry {
                            "film_global" => op.batch * op.c_out,
                            "group_norm" => op.batch * op.groups,
                            "ddim_step" => op.count,
                            _ => op.c_out * op.batch * op.t_out,
                        };
                        buffers::workgroup_grid(invocations.div_ceil(WORKGROUP_SIZE))
                    }
                };
                Ok(Dispatch { label: entry, pipeline, bind_group, grid })
            })
            .collect::<Result<_>>()?;
        let (prepare, step) = jobs.split_at(program.prepare.len());
        let mut order: Vec<&Dispatch> = prepare.iter().collect();
        for _ in &schedule.steps {
            order.extend(step.iter());
        }
        let _ = dispatch::run(ctx, KERNEL, &order, None)?;
        let len = inputs.noise.len();
        let output = storage_output(ctx, "DP3 chunk", 4 * len as u64)?;
        ctx.scoped(KERNEL, || {
            let mut encoder =
                ctx.device.create_command_encoder(&wgpu::CommandEncoderDescriptor { label: Some(KERNEL) });
            encoder.copy_buffer_to_buffer(&arena, 4 * u64::from(program.sample), &output, 0, 4 * len as u64);
            let _ = ctx.queue.submit([encoder.finish()]);
            Ok(())
        })?;
        let channel_major: Vec<f32> = buffers::read_back(ctx, KERNEL, &output, len)?;
        Ok(super::from_channel_major(&channel_major, self.weights.action_dim))
    }
}
