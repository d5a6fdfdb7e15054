//! Critic ensembles as single candle custom ops: [`EnsembleMlp`], every member a whole ReLU MLP (TQC, REDQ,
//! AQE), and [`EnsembleLinear`], one layer for every member (DroQ, whose layers have dropout and LayerNorm
//! between them); forward and backward written against gemm, the members split over two threads when the
//! layers are wide. [`Ensemble`] holds an [`EnsembleMlp`]'s weights.
//!
//! Why one op for the whole ensemble: REDQ runs 20 critic steps of 10 critics per env step. As candle ops,
//! each layer of each critic is several graph nodes, and every node's backward allocates, zero-fills and adds
//! its gradients; at 64 units that overhead is most of the time. Here candle sees one node: the op keeps the
//! hidden activations its forward computed for its own backward, computes only the gradients something
//! tracks, and each thread runs its members end to end (forward, then backward through all layers).
//!
//! Shapes: x (batch, inputs) is shared by the members (the critics all see concat(s, a)); `params` is
//! (members, per_member), each row one member's layers `[W1 (in x h1), b1, W2 (h1 x h2), b2, ...]`, W stored
//! (in, out); the output is (members, batch, outputs).

mod linear;

pub use linear::EnsembleLinear;

use crate::nn::{f32_slice, matmul, with_f32, Mlp};
use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Shape, Tensor, Var};
use rand_chacha::ChaCha8Rng;
use std::sync::Mutex;

pub struct EnsembleMlp {
    /// Layer widths, inputs first: [in, h1, h2, out] for two hidden layers.
    pub sizes: Vec<usize>,
    /// Run half of the members on a second thread.
    pub parallel: bool,
    /// The forward's hidden activations (after ReLU), per member, for the backward.
    hidden: Mutex<Vec<f32>>,
}

impl EnsembleMlp {
    pub fn new(sizes: &[usize], parallel: bool) -> EnsembleMlp {
        EnsembleMlp { sizes: sizes.to_vec(), parallel, hidden: Mutex::new(Vec::new()) }
    }

    /// Parameters of one member: every layer's weights and biases.
    pub fn per_member(sizes: &[usize]) -> usize {
        sizes.windows(2).map(|p| p[0] * p[1] + p[1]).sum()
    }

    /// Offsets of each layer's (W, b) within a member's row.
    fn layer_offsets(&self) -> Vec<(usize, usize)> {
        let mut offset = 0;
        self.sizes
            .windows(2)
            .map(|p| {
                let w = offset;
                offset += p[0] * p[1];
                let b = offset;
                offset += p[1];
                (w, b)
            })
            .collect()
    }

    /// Hidden activations one member keeps for a batch of `batch` rows.
    fn hidden_per_member(&self, batch: usize) -> usize {
        batch * self.sizes[1..self.sizes.len() - 1].iter().sum::<usize>()
    }
}

/// Splits `members` into the two halves' ranges (all on the first when not parallel) and runs
/// `work(range, slices of each of outs for that range)` for each half, the second on its own thread.
fn split_members<R: Send>(
    members: usize,
    parallel: bool,
    outs: Vec<(&mut [f32], usize)>,
    work: impl Fn(std::ops::Range<usize>, Vec<&mut [f32]>) -> R + Sync,
) -> Vec<R> {
    let half = if parallel && members > 1 { members / 2 } else { members };
    let (mut first, mut second) = (Vec::new(), Vec::new());
    for (out, per_member) in outs {
        let (a, b) = out.split_at_mut(half * per_member);
        first.push(a);
        second.push(b);
    }
    if half == members {
        return vec![work(0..members, first)];
    }
    let work = &work;
    let (mine, other) = crate::nn::on_two_threads(
        move || work(0..half, first),
        move || work(half..members, second),
    );
    vec![mine, other]
}

/// One block of an ensemble op's input columns: `batch` rows of `width` values, row-major. The input x is
/// its blocks side by side (concat(s, a) as s and a): the op reads each where it is, so no concatenated copy
/// is made, and computes a block's gradient only when something tracks it (the action's, in a policy loss).
type Block<'a> = (&'a [f32], usize);

/// The blocks' first `rows` rows and the rest.
fn rows_of<'a>(blocks: &[Block<'a>], rows: usize) -> (Vec<Block<'a>>, Vec<Block<'a>>) {
    blocks
        .iter()
        .map(|&(data, width)| {
            let (first, rest) = data.split_at(rows * width);
            ((first, width), (rest, width))
        })
        .unzip()
}

impl EnsembleMlp {
    /// The forward pass of every member on the input `blocks`: (y (members, batch, outputs), the hidden
    /// activations kept for the backward). Members split over two threads; a single member (a policy)
    /// splits its batch instead, each thread running the whole network on half of the rows (its hidden
    /// activations are then kept as those of two members of half the batch).
    fn forward_blocks(
        &self,
        blocks: &[Block],
        params: &[f32],
        (batch, members): (usize, usize),
    ) -> (Vec<f32>, Vec<f32>) {
        let outputs = *self.sizes.last().unwrap();
        let kept = self.hidden_per_member(batch);
        let mut y = vec![0.0f32; members * batch * outputs];
        let mut hidden = vec![0.0f32; members * kept];
        if let Some(first_rows) = self.row_split(batch, members) {
            let (y0, y1) = y.split_at_mut(first_rows * outputs);
            let (h0, h1) = hidden.split_at_mut(self.hidden_per_member(first_rows));
            let (b0, b1) = rows_of(blocks, first_rows);
            crate::nn::on_two_threads(
                || self.forward_members(&b0, params, (first_rows, 0..1), (y0, h0)),
                || self.forward_members(&b1, params, (batch - first_rows, 0..1), (y1, h1)),
            );
            return (y, hidden);
        }
        split_members(
            members,
            self.parallel,
            vec![(&mut y, batch * outputs), (&mut hidden, kept)],
            |range, mut outs| {
                let hidden_part = outs.pop().unwrap();
                let y_part = outs.pop().unwrap();
                self.forward_members(blocks, params, (batch, range), (y_part, hidden_part));
            },
        );
        (y, hidden)
    }

    /// The rows the first thread takes when a single member splits its batch over two threads.
    fn row_split(&self, batch: usize, members: usize) -> Option<usize> {
        (self.parallel && members == 1 && batch >= 2).then_some(batch / 2)
    }

    /// The forward pass of the members in `range` on `batch` rows, into their outputs and kept activations.
    fn forward_members(
        &self,
        blocks: &[Block],
        params: &[f32],
        (batch, range): (usize, std::ops::Range<usize>),
        (y_part, hidden_part): (&mut [f32], &mut [f32]),
    ) {
        let (row, outputs) = (Self::per_member(&self.sizes), *self.sizes.last().unwrap());
        let offsets = self.layer_offsets();
        let kept = self.hidden_per_member(batch);
        let members_here =
            y_part.chunks_exact_mut(batch * outputs).zip(hidden_part.chunks_exact_mut(kept));
        for (e, (y_e, hidden_e)) in range.zip(members_here) {
            let p = &params[e * row..(e + 1) * row];
            let (mut y_e, mut hidden_rest) = (Some(y_e), hidden_e);
            let mut input: Vec<Block> = blocks.to_vec();
            for (l, pair) in self.sizes.windows(2).enumerate() {
                let fan_out = pair[1];
                let last = l + 2 == self.sizes.len();
                // Hidden layers write into the kept activations, the last one into y.
                let out: &mut [f32] = if last {
                    y_e.take().expect("one last layer")
                } else {
                    let (this, rest) =
                        std::mem::take(&mut hidden_rest).split_at_mut(batch * fan_out);
                    hidden_rest = rest;
                    this
                };
                let (w, b) = offsets[l];
                for r in out.chunks_exact_mut(fan_out) {
                    r.copy_from_slice(&p[b..b + fan_out]);
                }
                // x W = sum over blocks of block * (W's rows for that block's columns).
                let mut first_row = 0;
                for &(data, width) in &input {
                    let rows = &p[w + first_row * fan_out..w + (first_row + width) * fan_out];
                    matmul(
                        (batch, fan_out, width),
                        out,
                        true,
                        data,
                        (width as isize, 1),
                        rows,
                        (fan_out as isize, 1),
                    );
                    first_row += width;
                }
                if !last {
                    for v in out.iter_mut() {
                        *v = v.max(0.0);
                    }
                }
                input = vec![(out, fan_out)];
            }
        }
    }

    /// The backward pass: the gradient of each input block that `want_dx` asks for (summed over the
    /// members, which share the input), and of the parameters if `want_dparams`.
    fn backward_blocks(
        &self,
        (blocks, want_dx): (&[Block], &[bool]),
        (params, want_dparams): (&[f32], bool),
        dy: &[f32],
        (batch, members): (usize, usize),
    ) -> (Vec<Option<Vec<f32>>>, Option<Vec<f32>>) {
        let (row, outputs) = (Self::per_member(&self.sizes), *self.sizes.last().unwrap());
        let guard = self.hidden.lock().expect("ensemble-mlp cache");
        let hidden: &[f32] = &guard;
        let dparams_row = if want_dparams { row } else { 0 };
        if let Some(first_rows) = self.row_split(batch, members) {
            // Each half of the rows: its input and output gradient rows, its kept activations, its own
            // parameter gradient; the two parameter gradients add up, the input gradients stack.
            let (b0, b1) = rows_of(blocks, first_rows);
            let (dy0, dy1) = dy.split_at(first_rows * outputs);
            let (h0, h1) = hidden.split_at(self.hidden_per_member(first_rows));
            let half = |b: &[Block], rows: usize, dy: &[f32], h: &[f32]| {
                let mut dparams = vec![0.0f32; dparams_row];
                let dxs = self.backward_members(
                    (b, want_dx),
                    params,
                    (dy, h),
                    rows,
                    (0..1, &mut dparams),
                );
                (dxs, dparams)
            };
            let ((dx0, mut dparams), (dx1, dparams1)) = crate::nn::on_two_threads(
                || half(&b0, first_rows, dy0, h0),
                || half(&b1, batch - first_rows, dy1, h1),
            );
            dparams.iter_mut().zip(&dparams1).for_each(|(a, b)| *a += b);
            let dxs = dx0
                .into_iter()
                .zip(dx1)
                .map(|(first, second)| {
                    first.zip(second).map(|(first, second)| [first, second].concat())
                })
                .collect();
            return (dxs, want_dparams.then_some(dparams));
        }
        let kept = self.hidden_per_member(batch);
        let mut dparams = vec![0.0f32; members * dparams_row];
        let halves = split_members(
            members,
            self.parallel,
            vec![(&mut dparams, dparams_row)],
            |range, mut outs| {
                let dparams_part = outs.pop().unwrap();
                let h = &hidden[range.start * kept..range.end * kept];
                let dy = &dy[range.start * batch * outputs..range.end * batch * outputs];
                self.backward_members(
                    (blocks, want_dx),
                    params,
                    (dy, h),
                    batch,
                    (range, dparams_part),
                )
            },
        );
        // The halves' input gradients add up.
        let mut halves = halves.into_iter();
        let mut dxs = halves.next().expect("at least one half");
        for half in halves {
            for (sum, part) in dxs.iter_mut().zip(half) {
                if let (Some(sum), Some(part)) = (sum.as_mut(), part) {
                    sum.iter_mut().zip(&part).for_each(|(a, b)| *a += b);
                }
            }
        }
        (dxs, want_dparams.then_some(dparams))
    }

    /// The backward pass of the members in `range` on `batch` rows: `dy` and `hidden` are theirs (from the
    /// range's first member), `dparams_part` their parameter gradient rows (empty: not wanted). Returns the
    /// input blocks' gradients summed over these members.
    fn backward_members(
        &self,
        (blocks, want_dx): (&[Block], &[bool]),
        params: &[f32],
        (dy, hidden): (&[f32], &[f32]),
        batch: usize,
        (range, dparams_part): (std::ops::Range<usize>, &mut [f32]),
    ) -> Vec<Option<Vec<f32>>> {
        let (row, outputs) = (Self::per_member(&self.sizes), *self.sizes.last().unwrap());
        let widest = *self.sizes.iter().max().unwrap();
        let offsets = self.layer_offsets();
        let kept = self.hidden_per_member(batch);
        let want_dparams = !dparams_part.is_empty();
        let mut dxs: Vec<Option<Vec<f32>>> = blocks
            .iter()
            .zip(want_dx)
            .map(|(&(_, width), &want)| want.then(|| vec![0.0f32; batch * width]))
            .collect();
        let (mut grad, mut next_grad) =
            (vec![0.0f32; batch * widest], vec![0.0f32; batch * widest]);
        for (i, e) in range.enumerate() {
            let p = &params[e * row..(e + 1) * row];
            let h = &hidden[i * kept..(i + 1) * kept];
            // The kept hidden activations: the input of every layer but the first.
            let mut hidden_inputs: Vec<&[f32]> = Vec::new();
            let mut start = 0;
            for &width in &self.sizes[1..self.sizes.len() - 1] {
                hidden_inputs.push(&h[start..start + batch * width]);
                start += batch * width;
            }
            grad[..batch * outputs]
                .copy_from_slice(&dy[i * batch * outputs..(i + 1) * batch * outputs]);
            for l in (0..self.sizes.len() - 1).rev() {
                let (fan_in, fan_out) = (self.sizes[l], self.sizes[l + 1]);
                let (w, b) = offsets[l];
                let g = &grad[..batch * fan_out];
                let inputs: Vec<Block> =
                    if l == 0 { blocks.to_vec() } else { vec![(hidden_inputs[l - 1], fan_in)] };
                if want_dparams {
                    let dp = &mut dparams_part[i * row..(i + 1) * row];
                    // dW = x^T g (block by block: each block's rows of W), db = column sums of g
                    let mut first_row = 0;
                    for &(a, width) in &inputs {
                        let start = w + first_row * fan_out;
                        matmul(
                            (width, fan_out, batch),
                            &mut dp[start..start + width * fan_out],
                            false,
                            a,
                            (1, width as isize),
                            g,
                            (fan_out as isize, 1),
                        );
                        first_row += width;
                    }
                    let db = &mut dp[b..b + fan_out];
                    for r in g.chunks_exact(fan_out) {
                        for (s, v) in db.iter_mut().zip(r) {
                            *s += v;
                        }
                    }
                }
                let w_t = (1, fan_out as isize);
                if l == 0 {
                    // dx_block += g W_block^T, summed over the members sharing x
                    let mut first_row = 0;
                    for (&(_, width), dx) in blocks.iter().zip(dxs.iter_mut()) {
                        if let Some(dx) = dx {
                            let start = w + first_row * fan_out;
                            matmul(
                                (batch, width, fan_out),
                                dx,
                                true,
                                g,
                                (fan_out as isize, 1),
                                &p[start..start + width * fan_out],
                                w_t,
                            );
                        }
                        first_row += width;
                    }
                    break;
                }
                // Back through the layer, then through the ReLU that made its input.
                let below = &mut next_grad[..batch * fan_in];
                matmul(
                    (batch, fan_in, fan_out),
                    below,
                    false,
                    g,
                    (fan_out as isize, 1),
                    &p[w..w + fan_in * fan_out],
                    w_t,
                );
                for (d, &v) in below.iter_mut().zip(hidden_inputs[l - 1]) {
                    *d = if v > 0.0 { *d } else { 0.0 };
                }
                std::mem::swap(&mut grad, &mut next_grad);
            }
        }
        dxs
    }

    /// (batch, members) of blocks of these widths and params of these dims, or an error naming the shapes.
    fn check_blocks(
        &self,
        blocks: &[&[usize]],
        params: &[usize],
    ) -> candle_core::Result<(usize, usize)> {
        let batch = blocks.first().and_then(|d| d.first()).copied().unwrap_or(0);
        let widths: Option<usize> = blocks
            .iter()
            .map(|d| match d {
                [rows, width] if *rows == batch => Some(*width),
                _ => None,
            })
            .sum();
        match (widths, params) {
            (Some(inputs), [members, row])
                if inputs == self.sizes[0] && *row == Self::per_member(&self.sizes) =>
            {
                Ok((batch, *members))
            }
            _ => candle_core::bail!(
                "ensemble-mlp: inputs {blocks:?} and params {params:?} do not fit layers {:?}",
                self.sizes
            ),
        }
    }
}

/// x (batch, inputs) and the parameters.
impl CustomOp2 for EnsembleMlp {
    fn name(&self) -> &'static str {
        "ensemble-mlp"
    }

    fn cpu_fwd(
        &self,
        x: &CpuStorage,
        xl: &Layout,
        params: &CpuStorage,
        pl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, members) = self.check_blocks(&[xl.dims()], pl.dims())?;
        let op = CustomOp2::name(self);
        let (x, params) = (f32_slice(op, x, xl)?, f32_slice(op, params, pl)?);
        let (y, hidden) = self.forward_blocks(&[(x, self.sizes[0])], params, (batch, members));
        *self.hidden.lock().expect("ensemble-mlp cache") = hidden;
        let outputs = *self.sizes.last().unwrap();
        Ok((CpuStorage::F32(y), Shape::from((members, batch, outputs))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        params: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>)> {
        let (batch, members) = self.check_blocks(&[x.dims()], params.dims())?;
        let (want_dx, want_dparams) = (x.track_op(), params.track_op());
        if !want_dx && !want_dparams {
            return Ok((None, None));
        }
        let op = CustomOp2::name(self);
        let (mut dxs, dparams) = with_f32(op, x, |x_data| {
            with_f32(op, params, |p_data| {
                with_f32(op, dy, |dy_data| {
                    Ok(self.backward_blocks(
                        (&[(x_data, self.sizes[0])], &[want_dx]),
                        (p_data, want_dparams),
                        dy_data,
                        (batch, members),
                    ))
                })
            })
        })?;
        let dx =
            dxs.pop().flatten().map(|d| Tensor::from_vec(d, x.shape(), x.device())).transpose()?;
        let dparams =
            dparams.map(|d| Tensor::from_vec(d, params.shape(), params.device())).transpose()?;
        Ok((dx, dparams))
    }
}

/// Q(s, a)-style input given as two blocks, s (batch, s_width) and a (batch, a_width), and the parameters:
/// the first layer reads both in place, and only the tracked ones get a gradient.
impl CustomOp3 for EnsembleMlp {
    fn name(&self) -> &'static str {
        "ensemble-mlp"
    }

    fn cpu_fwd(
        &self,
        s: &CpuStorage,
        sl: &Layout,
        a: &CpuStorage,
        al: &Layout,
        params: &CpuStorage,
        pl: &Layout,
    ) -> candle_core::Result<(CpuStorage, Shape)> {
        let (batch, members) = self.check_blocks(&[sl.dims(), al.dims()], pl.dims())?;
        let op = CustomOp3::name(self);
        let (s_data, a_data) = (f32_slice(op, s, sl)?, f32_slice(op, a, al)?);
        let blocks = [(s_data, sl.dims()[1]), (a_data, al.dims()[1])];
        let (y, hidden) =
            self.forward_blocks(&blocks, f32_slice(op, params, pl)?, (batch, members));
        *self.hidden.lock().expect("ensemble-mlp cache") = hidden;
        let outputs = *self.sizes.last().unwrap();
        Ok((CpuStorage::F32(y), Shape::from((members, batch, outputs))))
    }

    fn bwd(
        &self,
        s: &Tensor,
        a: &Tensor,
        params: &Tensor,
        _y: &Tensor,
        dy: &Tensor,
    ) -> candle_core::Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (batch, members) = self.check_blocks(&[s.dims(), a.dims()], params.dims())?;
        let want = [s.track_op(), a.track_op()];
        let want_dparams = params.track_op();
        if want == [false, false] && !want_dparams {
            return Ok((None, None, None));
        }
        let op = CustomOp3::name(self);
        let (dxs, dparams) = with_f32(op, s, |s_data| {
            with_f32(op, a, |a_data| {
                with_f32(op, params, |p_data| {
                    with_f32(op, dy, |dy_data| {
                        let blocks = [(s_data, s.dim(1)?), (a_data, a.dim(1)?)];
                        Ok(self.backward_blocks(
                            (&blocks, &want),
                            (p_data, want_dparams),
                            dy_data,
                            (batch, members),
                        ))
                    })
                })
            })
        })?;
        let mut dxs = dxs.into_iter();
        let mut block_grad = |t: &Tensor| {
            dxs.next().flatten().map(|d| Tensor::from_vec(d, t.shape(), t.device())).transpose()
        };
        let (ds, da) = (block_grad(s)?, block_grad(a)?);
        let dparams =
            dparams.map(|d| Tensor::from_vec(d, params.shape(), params.device())).transpose()?;
        Ok((ds, da, dparams))
    }
}

/// The weights of an [`EnsembleMlp`]: `members` independent ReLU MLPs of the same widths, in one
/// (members, per-member) variable, each row one member's layers `[W1, b1, W2, b2, ...]` (W stored (in, out)).
pub struct Ensemble {
    pub params: Var,
    sizes: Vec<usize>,
    /// Wide members run in two halves on two threads.
    parallel: bool,
}

impl Ensemble {
    /// Each member initialised as its own PyTorch-default MLP of widths `sizes` (inputs first), member after
    /// member.
    pub fn pytorch_default(
        members: usize,
        sizes: &[usize],
        rng: &mut ChaCha8Rng,
    ) -> candle_core::Result<Ensemble> {
        let mut rows = Vec::with_capacity(members);
        for _ in 0..members {
            let net = Mlp::pytorch_default(sizes, crate::nn::Activation::Relu, rng)?;
            let parts = net
                .layers
                .iter()
                .flat_map(|l| [l.weight.flatten_all(), l.bias.flatten_all()])
                .collect::<candle_core::Result<Vec<_>>>()?;
            rows.push(Tensor::cat(&parts, 0)?);
        }
        Ensemble::from_members(sizes, &rows)
    }

    /// An ensemble of the given members, each a flat row of its layers `[W1 (in x h1), b1, W2, b2, ...]`
    /// with W stored (in, out).
    pub fn from_members(sizes: &[usize], rows: &[Tensor]) -> candle_core::Result<Ensemble> {
        let row = EnsembleMlp::per_member(sizes);
        if let Some(bad) = rows.iter().find(|r| r.dims() != [row]) {
            candle_core::bail!(
                "ensemble: a member of {:?} values for layers {sizes:?} ({row})",
                bad.dims()
            );
        }
        Ok(Ensemble {
            params: Var::from_tensor(&Tensor::stack(rows, 0)?)?,
            sizes: sizes.to_vec(),
            parallel: crate::nn::splits_members(sizes[1]),
        })
    }

    /// Each member's layer widths, inputs first.
    pub fn sizes(&self) -> &[usize] {
        &self.sizes
    }

    pub fn members(&self) -> usize {
        self.params.dim(0).expect("a (members, per-member) variable")
    }

    fn run(&self, params: &Tensor, x: &Tensor) -> candle_core::Result<Tensor> {
        x.apply_op2(params, EnsembleMlp::new(&self.sizes, self.parallel))
    }

    /// Every member's outputs for the shared input `x` (batch, inputs): (members, batch, outputs).
    pub fn forward(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.run(self.params.as_tensor(), x)
    }

    /// The outputs with the weights cut from the graph: gradients reach `x` only (a policy loss).
    pub fn forward_frozen(&self, x: &Tensor) -> candle_core::Result<Tensor> {
        self.run(&self.params.as_tensor().detach(), x)
    }

    /// The outputs of the `chosen` members only, (chosen, batch, outputs), without weight gradients.
    pub fn forward_members(&self, x: &Tensor, chosen: &[u32]) -> candle_core::Result<Tensor> {
        let index = Tensor::from_slice(chosen, chosen.len(), x.device())?;
        let params = self.params.as_tensor().detach().index_select(&index, 0)?;
        self.run(&params, x)
    }

    /// Every member's outputs for the input concat(s, a), given as its two parts `(s, a)` so that it is never
    /// copied together: (members, batch, outputs). The weights get gradients unless `frozen`; s and a get
    /// them when they track one (a policy loss through frozen critics: the action's only).
    pub fn forward_pair(
        &self,
        (s, a): (&Tensor, &Tensor),
        frozen: bool,
    ) -> candle_core::Result<Tensor> {
        let params = match frozen {
            true => self.params.as_tensor().detach(),
            false => self.params.as_tensor().clone(),
        };
        self.run_pair(&params, (s, a))
    }

    /// [`Ensemble::forward_pair`] of the `chosen` members only, (chosen, batch, outputs), without weight
    /// gradients.
    pub fn forward_members_pair(
        &self,
        (s, a): (&Tensor, &Tensor),
        chosen: &[u32],
    ) -> candle_core::Result<Tensor> {
        let index = Tensor::from_slice(chosen, chosen.len(), s.device())?;
        let params = self.params.as_tensor().detach().index_select(&index, 0)?;
        self.run_pair(&params, (s, a))
    }

    fn run_pair(&self, params: &Tensor, (s, a): (&Tensor, &Tensor)) -> candle_core::Result<Tensor> {
        let op = EnsembleMlp::new(&self.sizes, self.parallel);
        s.contiguous()?.apply_op3(&a.contiguous()?, params, op)
    }

    pub fn vars(&self) -> Vec<Var> {
        vec![self.params.clone()]
    }

    /// A copy whose weights are a separate variable (the target critics).
    pub fn duplicate(&self) -> candle_core::Result<Ensemble> {
        Ok(Ensemble {
            params: Var::from_tensor(&self.params.as_tensor().copy()?)?,
            sizes: self.sizes.clone(),
            parallel: self.parallel,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nn::testing::{close as close_within, values};
    use candle_core::{Device, D};

    fn close(a: &Tensor, b: &Tensor) -> bool {
        close_within(a, b, 1e-4)
    }

    /// The same ensemble in candle's own ops: per member, per layer, matmul + bias (+ ReLU).
    fn reference(x: &Tensor, params: &Tensor, sizes: &[usize]) -> Tensor {
        let members = params.dim(0).unwrap();
        let outs: Vec<Tensor> = (0..members)
            .map(|e| {
                let row = params.get(e).unwrap();
                let (mut h, mut offset) = (x.clone(), 0);
                for (l, pair) in sizes.windows(2).enumerate() {
                    let w = row
                        .narrow(0, offset, pair[0] * pair[1])
                        .unwrap()
                        .reshape((pair[0], pair[1]))
                        .unwrap();
                    offset += pair[0] * pair[1];
                    let b = row.narrow(0, offset, pair[1]).unwrap();
                    offset += pair[1];
                    h = h.matmul(&w).unwrap().broadcast_add(&b).unwrap();
                    if l + 2 < sizes.len() {
                        h = h.relu().unwrap();
                    }
                }
                h
            })
            .collect();
        Tensor::stack(&outs, 0).unwrap()
    }

    /// Forward and both gradients agree with candle's own ops, on one thread and on two (three members split
    /// by members, one member by rows: a batch of 7 as 3 and 4), and frozen parameters get no gradient.
    #[test]
    fn ensemble_mlp_matches_candles_own_ops() {
        for members in [3, 1] {
            matches_candles_own_ops(members);
        }
    }

    fn matches_candles_own_ops(members: usize) {
        let device = Device::Cpu;
        let (sizes, batch) = ([4, 6, 5, 2], 7);
        let row = EnsembleMlp::per_member(&sizes);
        let x = Var::from_tensor(
            &Tensor::from_vec(values(batch * 4, 0.3), (batch, 4), &device).unwrap(),
        )
        .unwrap();
        let params = Var::from_tensor(
            &Tensor::from_vec(values(members * row, 0.1), (members, row), &device).unwrap(),
        )
        .unwrap();
        let weights =
            Tensor::from_vec(values(members * batch * 2, 0.2), (members, batch, 2), &device)
                .unwrap();
        let loss = |y: &Tensor| (y * &weights).unwrap().sum_all().unwrap();
        let expected = reference(x.as_tensor(), params.as_tensor(), &sizes);
        let expected_grads = loss(&expected).backward().unwrap();
        for parallel in [false, true] {
            let ours = x
                .as_tensor()
                .apply_op2(params.as_tensor(), EnsembleMlp::new(&sizes, parallel))
                .unwrap();
            assert!(close(&ours, &expected), "forward, parallel {parallel}, {members} members");
            let grads = loss(&ours).backward().unwrap();
            for v in [&x, &params] {
                assert!(
                    close(grads.get(v).unwrap(), expected_grads.get(v).unwrap()),
                    "gradient of {:?}, parallel {parallel}, {members} members",
                    v.dims()
                );
            }
        }
        let frozen = x
            .as_tensor()
            .apply_op2(&params.as_tensor().detach(), EnsembleMlp::new(&sizes, false))
            .unwrap();
        let grads = frozen.sum(D::Minus1).unwrap().sum_all().unwrap().backward().unwrap();
        assert!(grads.get(&params).is_none() && grads.get(&x).is_some());
    }

    /// The input given as two blocks (s, a) is the concatenated input: the same outputs and the same
    /// gradients of s, a (the concatenation's columns) and the weights, on one thread and on two; with only
    /// the action tracked (a policy loss through frozen critics), only the action gets one.
    #[test]
    fn two_input_blocks_are_their_concatenation() {
        let device = Device::Cpu;
        let (sizes, members, batch, s_width) = ([5, 6, 4, 2], 2, 7, 3);
        let row = EnsembleMlp::per_member(&sizes);
        let var = |n: usize, scale: f32, shape: (usize, usize)| {
            Var::from_tensor(&Tensor::from_vec(values(n, scale), shape, &device).unwrap()).unwrap()
        };
        let s = var(batch * s_width, 0.3, (batch, s_width));
        let a = var(batch * (5 - s_width), -0.5, (batch, 5 - s_width));
        let params = var(members * row, 0.1, (members, row));
        let weights =
            Tensor::from_vec(values(members * batch * 2, 0.2), (members, batch, 2), &device)
                .unwrap();
        let loss = |y: &Tensor| (y * &weights).unwrap().sum_all().unwrap();
        let x = Tensor::cat(&[s.as_tensor(), a.as_tensor()], 1).unwrap();
        let expected = x.apply_op2(params.as_tensor(), EnsembleMlp::new(&sizes, false)).unwrap();
        let expected_grads = loss(&expected).backward().unwrap();
        for parallel in [false, true] {
            let op = EnsembleMlp::new(&sizes, parallel);
            let ours = s.as_tensor().apply_op3(a.as_tensor(), params.as_tensor(), op).unwrap();
            assert!(close(&ours, &expected), "forward, parallel {parallel}");
            let grads = loss(&ours).backward().unwrap();
            for v in [&s, &a, &params] {
                assert!(
                    close(grads.get(v).unwrap(), expected_grads.get(v).unwrap()),
                    "gradient of {:?}, parallel {parallel}",
                    v.dims()
                );
            }
        }
        let op = EnsembleMlp::new(&sizes, true);
        let frozen = s
            .as_tensor()
            .detach()
            .apply_op3(a.as_tensor(), &params.as_tensor().detach(), op)
            .unwrap();
        let grads = loss(&frozen).backward().unwrap();
        assert!(grads.get(&params).is_none() && grads.get(&s).is_none());
        assert!(close(grads.get(&a).unwrap(), expected_grads.get(&a).unwrap()));
    }

    #[test]
    fn rejects_shapes_that_do_not_fit() {
        let device = Device::Cpu;
        let x = Tensor::zeros((5, 3), candle_core::DType::F32, &device).unwrap();
        let params = Tensor::zeros((2, 10), candle_core::DType::F32, &device).unwrap();
        let error = x.apply_op2(&params, EnsembleMlp::new(&[4, 6, 1], false)).unwrap_err();
        assert!(error.to_string().contains("do not fit"), "{error}");
    }
}
