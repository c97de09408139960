//! A 2-D convolution that runs on the matrix multiply: im2col (a custom op,
//! forward and backward) followed by candle's multi-threaded gemm.
//!
//! candle 0.11's CPU `conv2d` uses its own tiled kernel, which reaches
//! 11-23% of the matmul peak on the backbone's shapes, and its backward
//! goes through the direct `conv_transpose2d` kernel, slower still
//! (docs/benchmarks.md, "Where the time goes"). Here the input is unfolded
//! into columns `[B, C k k, H_out W_out]`, the kernel `[C_out, C k k]`
//! multiplies them (one batched gemm), and autograd does the rest: the
//! matmul's backward is two gemms, the unfolding's backward folds the
//! column gradient back (`Col2Im`, a scatter-add).
//!
//! A convolution whose unfolding exceeds 4 MB (training batches) runs as
//! one custom op over chunks of output columns, forward and backward
//! (`ChunkedConv`), so no allocation outgrows a chunk or the convolution's
//! input and output: tens of MB per step otherwise come fresh (and zeroed)
//! from the kernel.
//!
//! At inference ([`conv2d_bias_act`]) the models fold batch norm into the
//! kernel (`layers::fold_conv_bn`) and run each convolution as one op:
//! every sample's output columns are split into chunks whose unfolding
//! (512 KB) stays in cache between the copy and the gemm, the chunks run in
//! parallel, each in its thread's reused buffers, and the bias and ReLU
//! are applied as the product is written out.
//!
//! [`Kernels`] picks this path or candle's for every convolution of the
//! models (`set_kernels`), and with it the other fast paths (batch norm
//! folded at inference, the fused bilinear sampler); they agree within
//! float rounding (tests below and beside each, forward and gradients, odd
//! sizes and strides).

use candle_core::{CpuStorage, CustomOp1, Layout, Result, Shape, Tensor};
use std::sync::atomic::{AtomicU8, Ordering};

/// Which implementation the models' convolutions use.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Kernels {
    /// candle's own `conv2d` (the reference).
    Candle,
    /// im2col + gemm ([`conv2d`]).
    Fast,
}

static KERNELS: AtomicU8 = AtomicU8::new(0);

/// Sets the convolution path for the whole process.
pub fn set_kernels(k: Kernels) {
    KERNELS.store(
        match k {
            Kernels::Candle => 1,
            Kernels::Fast => 0,
        },
        Ordering::Relaxed,
    );
}

impl Kernels {
    /// The name `--kernels` takes and reports print.
    pub fn name(self) -> &'static str {
        match self {
            Kernels::Candle => "candle",
            Kernels::Fast => "fast",
        }
    }
}

/// The convolution path in use (default [`Kernels::Fast`]).
pub fn kernels() -> Kernels {
    match KERNELS.load(Ordering::Relaxed) {
        1 => Kernels::Candle,
        _ => Kernels::Fast,
    }
}

/// Geometry of one convolution's unfolding: output columns `col0 ..
/// col0 + cols` (all of them, or one chunk of a chunked op).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
struct Unfold {
    c: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    col0: usize,
    cols: usize,
}

impl Unfold {
    fn out(&self) -> (usize, usize) {
        (
            (self.h + 2 * self.pad - self.k) / self.stride + 1,
            (self.w + 2 * self.pad - self.k) / self.stride + 1,
        )
    }

    /// Every output column (the whole unfolding).
    fn all(c: usize, h: usize, w: usize, k: usize, stride: usize, pad: usize) -> Unfold {
        let mut u = Unfold {
            c,
            h,
            w,
            k,
            stride,
            pad,
            col0: 0,
            cols: 0,
        };
        let (ho, wo) = u.out();
        u.cols = ho * wo;
        u
    }

    /// Rows of the unfolding: C k k.
    fn rows(&self) -> usize {
        self.c * self.k * self.k
    }

    /// Columns per chunk so that `b` samples' chunk of unfolding holds
    /// about `floats` values (at least 256 columns, a multiple of 16).
    fn chunk_cols(&self, b: usize, floats: usize) -> usize {
        (floats / (self.rows() * b)).max(256).next_multiple_of(16)
    }

    /// This unfolding's columns in chunks of `chunk`, the last one partial.
    fn chunks(&self, chunk: usize) -> Vec<Unfold> {
        (self.col0..self.col0 + self.cols)
            .step_by(chunk)
            .map(|col0| Unfold {
                col0,
                cols: chunk.min(self.col0 + self.cols - col0),
                ..*self
            })
            .collect()
    }

    /// Calls `f(column offset, input offset, n)` for every run of `n`
    /// consecutive output columns of channel `c` (rows `c k k ..`, columns
    /// counted from `col0`) whose input lies inside the image (padding
    /// contributes zeros): input offsets advance by `stride` along a run,
    /// column offsets by 1.
    fn runs(&self, c: usize, mut f: impl FnMut(usize, usize, usize)) {
        let (ho, wo) = self.out();
        let l = self.cols;
        let (c0, c1) = (self.col0, self.col0 + self.cols);
        let (s, p) = (self.stride as isize, self.pad as isize);
        for ky in 0..self.k {
            for kx in 0..self.k {
                let row = ((c * self.k + ky) * self.k + kx) * l;
                // Output columns whose input column ox s + kx - p is inside [0, w).
                let lo = ((p - kx as isize).max(0) + s - 1) / s;
                let hi = ((self.w as isize - 1 + p - kx as isize).div_euclid(s) + 1).clamp(0, wo as isize);
                if lo >= hi {
                    continue;
                }
                for oy in c0 / wo..ho.min(c1.div_ceil(wo)) {
                    let iy = (oy * self.stride + ky) as isize - p;
                    if iy < 0 || iy >= self.h as isize {
                        continue;
                    }
                    // The run's output columns, clipped to this unfolding's range.
                    let start = (oy * wo + lo as usize).max(c0);
                    let end = (oy * wo + hi as usize).min(c1);
                    if start >= end {
                        continue;
                    }
                    let ix = (start - oy * wo) as isize * s + kx as isize - p;
                    f(
                        row + start - c0,
                        (c * self.h + iy as usize) * self.w + ix as usize,
                        end - start,
                    );
                }
            }
        }
    }
}

/// A custom op's contiguous f32 input, or an error naming the op and shape.
pub(crate) fn f32_slice<'a>(op: &str, s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(v) = s else {
        candle_core::bail!("{op}: only f32 is supported");
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&v[a..b]),
        None => candle_core::bail!("{op}: the input {:?} must be contiguous", l.shape()),
    }
}

/// The unfolding of `b` samples of `x` for `u`'s columns, [b, C k k, cols],
/// into `out`, written in order: only the padding is written as zeros,
/// nothing is zeroed first (`out` is cleared; a reused buffer keeps its
/// capacity, so nothing is allocated or zeroed by the kernel).
fn unfold_into(u: &Unfold, x: &[f32], b: usize, out: &mut Vec<f32>) {
    let (rows, cols) = (u.c * u.k * u.k, u.cols);
    let per_in = u.c * u.h * u.w;
    out.clear();
    out.reserve(b * rows * cols);
    for n in 0..b {
        let xi = &x[n * per_in..(n + 1) * per_in];
        for c in 0..u.c {
            u.runs(c, |dst, src, len| {
                out.resize(n * rows * cols + dst, 0.0);
                if u.stride == 1 {
                    out.extend_from_slice(&xi[src..src + len]);
                } else {
                    // A strided run: one slice iterator, no index checks per value.
                    out.extend(xi[src..].iter().step_by(u.stride).take(len));
                }
            });
        }
    }
    out.resize(b * rows * cols, 0.0);
}

/// Adds the column gradient `g` [b, C k k, cols] of `u`'s columns into the
/// input gradient `dx` [b, C, H, W] (the fold, the unfolding's transpose).
fn fold_into(u: &Unfold, g: &[f32], b: usize, dx: &mut [f32]) {
    let per_col = u.c * u.k * u.k * u.cols;
    let plane = u.h * u.w;
    crate::parallel::for_each(dx.chunks_mut(plane).enumerate(), |(j, o)| {
        let (n, c) = (j / u.c, j % u.c);
        if n >= b {
            return;
        }
        let gi = &g[n * per_col..(n + 1) * per_col];
        let base = c * plane;
        u.runs(c, |col, dst, len| {
            // Slice iterators (contiguous at stride 1: vectorised), no index checks per value.
            let run = o[dst - base..].iter_mut().step_by(u.stride);
            run.zip(&gi[col..col + len]).for_each(|(d, &v)| *d += v);
        });
    });
}

/// [B, C, H, W] -> [B, C k k, H_out W_out].
struct Im2Col(Unfold);

impl CustomOp1 for Im2Col {
    fn name(&self) -> &'static str {
        "im2col"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let u = self.0;
        let x = f32_slice("im2col", s, l)?;
        let b = l.shape().dims()[0];
        let (rows, cols) = (u.c * u.k * u.k, u.cols);
        let per_in = u.c * u.h * u.w;
        let mut out = vec![0f32; b * rows * cols];
        let per_c = u.k * u.k * cols;
        // Every (sample, channel) fills its own rows: in parallel.
        crate::parallel::for_each(out.chunks_mut(per_c).enumerate(), |(j, o)| {
            let (n, c) = (j / u.c, j % u.c);
            let xi = &x[n * per_in..(n + 1) * per_in];
            let base = c * per_c;
            u.runs(c, |dst, src, len| {
                let o = &mut o[dst - base..dst - base + len];
                if u.stride == 1 {
                    o.copy_from_slice(&xi[src..src + len]);
                } else {
                    o.iter_mut()
                        .zip(xi[src..].iter().step_by(u.stride))
                        .for_each(|(v, &a)| *v = a);
                }
            });
        });
        Ok((CpuStorage::F32(out), Shape::from((b, rows, cols))))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(grad.contiguous()?.apply_op1_no_bwd(&Col2Im(self.0))?))
    }
}

/// [B, C k k, H_out W_out] -> [B, C, H, W], summing the columns that read the same input.
struct Col2Im(Unfold);

impl CustomOp1 for Col2Im {
    fn name(&self) -> &'static str {
        "col2im"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let u = self.0;
        let g = f32_slice("col2im", s, l)?;
        let b = l.shape().dims()[0];
        let mut out = vec![0f32; b * u.c * u.h * u.w];
        fold_into(&u, g, b, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((b, u.c, u.h, u.w))))
    }
}

/// The unfolding of the convolution of `x` [B, C, H, W] by `weight`
/// [C_out, C, k, k] when the fast path takes it: f32, a square kernel, the
/// channels agreeing and the kernel fitting the padded input. `None`:
/// candle's `conv2d` must.
fn fast_unfolding(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<Option<Unfold>> {
    let (_, c_in, kh, kw) = weight.dims4()?;
    let (_, c, h, w) = x.dims4()?;
    if x.dtype() != candle_core::DType::F32 || kh != kw || c != c_in || h + 2 * padding < kh || w + 2 * padding < kw {
        return Ok(None);
    }
    Ok(Some(Unfold::all(c, h, w, kh, stride, padding)))
}

/// A k x k convolution without bias, `x` [B, C, H, W] (f32), `weight`
/// [C_out, C, k, k], square stride and zero padding: im2col + gemm. Other
/// dtypes, non-square kernels or a dilation go to candle's `conv2d`.
pub fn conv2d(x: &Tensor, weight: &Tensor, stride: usize, padding: usize) -> Result<Tensor> {
    let Some(u) = fast_unfolding(x, weight, stride, padding)? else {
        return x.conv2d(weight, padding, stride, 1, 1);
    };
    let (c_out, b) = (weight.dims()[0], x.dims()[0]);
    let (ho, wo) = u.out();
    let rows = u.rows();
    if b * rows * u.cols > TRAIN_CHUNK_FLOATS {
        // Larger than a chunk: one op over chunks, forward and backward.
        let op = ChunkedConv { whole: u, c_out };
        return x
            .contiguous()?
            .apply_op2(&weight.reshape((c_out, rows))?.contiguous()?, op);
    }
    let cols = x.contiguous()?.apply_op1(Im2Col(u))?;
    let kernel = weight.reshape((c_out, rows))?;
    kernel.broadcast_matmul(&cols)?.reshape((b, c_out, ho, wo))
}

/// A whole convolution as one op over chunks of output columns, for
/// training: forward and backward unfold one sample's cache-sized chunk at
/// a time into the worker's reused buffer, so nothing larger than the
/// convolution's input, output and one kernel gradient per sample is
/// allocated (the whole unfolding of a training batch runs to tens of MB,
/// which the allocator takes from and returns to the kernel, zeroed page
/// by page, on every step). Arguments x [B, C, H, W] and the kernel
/// [C_out, C k k].
#[derive(Debug, Clone, Copy)]
struct ChunkedConv {
    whole: Unfold,
    c_out: usize,
}

impl ChunkedConv {
    /// Columns per chunk: one sample's unfolding of about `CHUNK_FLOATS`.
    fn chunk(&self) -> usize {
        self.whole.chunk_cols(1, CHUNK_FLOATS)
    }
}

impl candle_core::CustomOp2 for ChunkedConv {
    fn name(&self) -> &'static str {
        "chunked-conv2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice("chunked-conv2d", s1, l1)?;
        let w = f32_slice("chunked-conv2d", s2, l2)?;
        let b = l1.shape().dims()[0];
        let u = self.whole;
        if w.len() != self.c_out * u.rows() || x.len() != b * u.c * u.h * u.w {
            candle_core::bail!(
                "chunked-conv2d: input {:?} and kernel {:?} do not fit the convolution",
                l1.shape(),
                l2.shape()
            );
        }
        let out = conv_forward(u, self.chunk(), self.c_out, x, w, b, |_, src, dst| {
            dst.copy_from_slice(src)
        });
        let (ho, wo) = u.out();
        Ok((CpuStorage::F32(out), Shape::from((b, self.c_out, ho, wo))))
    }

    fn bwd(&self, x: &Tensor, w: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let x = x.contiguous()?;
        let grads = x.apply_op3_no_bwd(&w.contiguous()?, &grad.contiguous()?, &ChunkedConvGrad(*self))?;
        let n = x.elem_count();
        let dx = grads.narrow(0, 0, n)?.reshape(x.dims())?;
        let dw = grads.narrow(0, n, w.elem_count())?.reshape(w.dims())?;
        Ok((Some(dx), Some(dw)))
    }
}

/// [`ChunkedConv`]'s backward: from x [B, C, H, W], the kernel [C_out, C
/// k k] and the output's gradient [B, C_out, H_out, W_out], the input's
/// gradient and then the kernel's, flat in one vector. One task per
/// sample (each owns its part of the input gradient and its own kernel
/// gradient, summed in sample order afterwards: deterministic); within a
/// task, chunk by chunk: unfold, the kernel's gradient += gradient x
/// unfoldingᵀ, the unfolding's gradient = kernelᵀ x gradient, folded into
/// the sample's input gradient.
struct ChunkedConvGrad(ChunkedConv);

impl candle_core::CustomOp3 for ChunkedConvGrad {
    fn name(&self) -> &'static str {
        "chunked-conv2d-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice("chunked-conv2d-grad", s1, l1)?;
        let w = f32_slice("chunked-conv2d-grad", s2, l2)?;
        let g = f32_slice("chunked-conv2d-grad", s3, l3)?;
        let u = self.0.whole;
        let b = l1.shape().dims()[0];
        let (rows, n, c_out) = (u.rows(), u.cols, self.0.c_out);
        let (per_in, per_out) = (u.c * u.h * u.w, c_out * n);
        if w.len() != c_out * rows || x.len() != b * per_in || g.len() != b * per_out {
            candle_core::bail!(
                "chunked-conv2d-grad: input {:?}, kernel {:?} and gradient {:?} do not fit the convolution",
                l1.shape(),
                l2.shape(),
                l3.shape()
            );
        }
        let mut out = vec![0f32; b * per_in + c_out * rows];
        let (dx, dw) = out.split_at_mut(b * per_in);
        let mut dws = vec![vec![0f32; c_out * rows]; b];
        let kernel_t = Mat::row_major(w, c_out, rows, rows).t();
        let chunks = u.chunks(self.0.chunk());
        crate::parallel::for_each(dx.chunks_mut(per_in).zip(&mut dws).enumerate(), |(s, (dx_s, dw_s))| {
            let xs = &x[s * per_in..(s + 1) * per_in];
            UNFOLDING.with_borrow_mut(|cols| {
                PRODUCT.with_borrow_mut(|dcols| {
                    for (i, part) in chunks.iter().enumerate() {
                        unfold_into(part, xs, 1, cols);
                        let unfolding = Mat::row_major(cols, rows, part.cols, part.cols);
                        let gs = Mat::row_major(&g[s * per_out + part.col0..], c_out, part.cols, n);
                        sgemm(gs, unfolding.t(), dw_s, i > 0);
                        dcols.resize(rows * part.cols, 0.0);
                        sgemm(kernel_t, gs, dcols, false);
                        fold_into(part, dcols, 1, dx_s);
                    }
                })
            });
        });
        for d in &dws {
            dw.iter_mut().zip(d).for_each(|(t, &v)| *t += v);
        }
        let len = out.len();
        Ok((CpuStorage::F32(out), Shape::from(len)))
    }
}

/// Floats of unfolded input (all samples) above which [`conv2d`] in
/// training runs as [`ChunkedConv`]: 4 MB.
const TRAIN_CHUNK_FLOATS: usize = 1 << 20;

/// Floats of one sample's unfolded input per chunk of [`conv2d_bias_act`]
/// and [`ChunkedConv`]: 512 KB, which stays in a core's L2 cache between
/// the unfolding and the gemm.
const CHUNK_FLOATS: usize = 1 << 17;

thread_local! {
    /// Each worker's unfolding and product buffers for [`ConvBiasAct`] and
    /// [`ChunkedConv`],
    /// reused across chunks and calls (nothing is allocated, and no fresh
    /// page zeroed, per chunk).
    static UNFOLDING: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
    static PRODUCT: std::cell::RefCell<Vec<f32>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// An f32 matrix view: `rows` x `cols`, element (i, j) at `data[i
/// row_stride + j col_stride]` (a transposed view swaps the strides).
#[derive(Clone, Copy)]
struct Mat<'a> {
    data: &'a [f32],
    rows: usize,
    cols: usize,
    row_stride: usize,
    col_stride: usize,
}

impl<'a> Mat<'a> {
    /// Row `i` starting at `data[i stride]`, its values consecutive.
    fn row_major(data: &'a [f32], rows: usize, cols: usize, stride: usize) -> Mat<'a> {
        Mat {
            data,
            rows,
            cols,
            row_stride: stride,
            col_stride: 1,
        }
    }

    /// The transposed view (no copy).
    fn t(self) -> Mat<'a> {
        Mat {
            rows: self.cols,
            cols: self.rows,
            row_stride: self.col_stride,
            col_stride: self.row_stride,
            ..self
        }
    }

    /// Whether every element lies inside `data` (rows and columns nonzero).
    fn fits(&self) -> bool {
        (self.rows - 1)
            .checked_mul(self.row_stride)
            .zip((self.cols - 1).checked_mul(self.col_stride))
            .and_then(|(a, b)| a.checked_add(b))
            .is_some_and(|last| last < self.data.len())
    }
}

/// `dst = lhs rhs`, or `dst += lhs rhs` when `accumulate`, on the calling
/// thread; `dst` row-major and contiguous (lhs.rows x rhs.cols). The gemm
/// crate's kernels (AVX2/AVX-512 chosen at run time), whose API takes raw
/// pointers; the bounds are checked here, so this function is safe to call.
fn sgemm(lhs: Mat<'_>, rhs: Mat<'_>, dst: &mut [f32], accumulate: bool) {
    let (m, n, k) = (lhs.rows, rhs.cols, lhs.cols);
    assert_eq!(rhs.rows, k, "sgemm: inner dimensions differ");
    if m == 0 || n == 0 {
        return;
    }
    assert!(dst.len() >= m * n, "sgemm: dst too short");
    if k == 0 {
        if !accumulate {
            dst[..m * n].fill(0.0);
        }
        return;
    }
    assert!(lhs.fits() && rhs.fits(), "sgemm: an operand is shorter than its shape");
    // SAFETY: the asserts above keep every element gemm reads (lhs[i
    // row_stride + l col_stride], rhs[l row_stride + j col_stride]) and
    // writes (dst[i n + j]) for i < m, j < n, l < k inside the slices; dst
    // is borrowed mutably, so nothing aliases it.
    #[allow(unsafe_code)]
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.as_mut_ptr(),
            1,
            n as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.col_stride as isize,
            lhs.row_stride as isize,
            rhs.data.as_ptr(),
            rhs.col_stride as isize,
            rhs.row_stride as isize,
            1.0,
            1.0,
            false,
            false,
            false,
            gemm::Parallelism::None,
        );
    }
}

/// The convolution of the `b` samples of `x` by the kernel `w` [C_out, C k
/// k] over `u`'s columns, [b, C_out, cols]: one task per sample and chunk
/// of `chunk` output columns, in parallel; each unfolds its chunk into its
/// thread's reused buffer (a 1 x 1 stride-1 convolution multiplies the
/// input itself), multiplies the kernel by it and hands every product row
/// to `write(kernel row, product row, output row)` while it is in cache.
fn conv_forward(
    u: Unfold,
    chunk: usize,
    c_out: usize,
    x: &[f32],
    w: &[f32],
    b: usize,
    write: impl Fn(usize, &[f32], &mut [f32]) + Sync,
) -> Vec<f32> {
    let (rows, n) = (u.rows(), u.cols);
    let per_in = u.c * u.h * u.w;
    let chunks = u.chunks(chunk);
    let pointwise = u.k == 1 && u.stride == 1 && u.pad == 0;
    let mut out = vec![0f32; b * c_out * n];
    // Each task's part of the output: its columns of every kernel row,
    // one disjoint slice per row (split off row by row, chunk by chunk).
    let mut tasks: Vec<(usize, Unfold, Vec<&mut [f32]>)> = Vec::with_capacity(b * chunks.len());
    for (s, sample) in out.chunks_mut(c_out * n).enumerate() {
        let first = tasks.len();
        tasks.extend(chunks.iter().map(|&part| (s, part, Vec::with_capacity(c_out))));
        for mut row in sample.chunks_mut(n) {
            for task in &mut tasks[first..] {
                let (segment, rest) = row.split_at_mut(task.1.cols);
                task.2.push(segment);
                row = rest;
            }
        }
    }
    let kernel = Mat::row_major(w, c_out, rows, rows);
    crate::parallel::for_each(tasks, |(s, part, rows_out)| {
        let xs = &x[s * per_in..(s + 1) * per_in];
        UNFOLDING.with_borrow_mut(|cols| {
            PRODUCT.with_borrow_mut(|product| {
                product.resize(c_out * part.cols, 0.0);
                let input = if pointwise {
                    // The input's own rows, from this chunk's first column.
                    Mat::row_major(&xs[part.col0..], rows, part.cols, n)
                } else {
                    unfold_into(&part, xs, 1, cols);
                    Mat::row_major(cols, rows, part.cols, part.cols)
                };
                sgemm(kernel, input, product, false);
                for (r, (dst, src)) in rows_out.into_iter().zip(product.chunks_exact(part.cols)).enumerate() {
                    write(r, src, dst);
                }
            })
        });
    });
    out
}

/// Inference convolution with the bias (and ReLU) applied in the same pass:
/// each task unfolds one sample's chunk of output columns into its
/// thread's reused buffer, multiplies the kernel by it (a single-threaded
/// gemm per task; the tasks run in parallel) and writes the product, bias
/// added, into its columns of the output while it is in cache. A 1 x 1
/// stride-1 convolution multiplies the input itself. Arguments x [B, C,
/// H, W], the kernel [C_out, C k k] and the bias [C_out]. Its backward (the
/// models' inference path also serves a frozen base whose codec trains
/// through it) is [`ChunkedConv`]'s, behind the ReLU's mask and the bias
/// sum; training of the base itself takes [`conv2d`].
#[derive(Debug, Clone, Copy)]
struct ConvBiasAct {
    whole: Unfold,
    c_out: usize,
    relu: bool,
}

impl ConvBiasAct {
    /// Columns per task: a cache-sized unfolding, and at least two tasks
    /// per sample when there is enough to split.
    fn chunk(&self) -> usize {
        let n = self.whole.cols;
        self.whole
            .chunk_cols(1, CHUNK_FLOATS)
            .min(n.div_ceil(2).next_multiple_of(16))
            .max(16)
    }
}

impl candle_core::CustomOp3 for ConvBiasAct {
    fn name(&self) -> &'static str {
        "conv2d-bias-act"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let x = f32_slice("conv2d-bias-act", s1, l1)?;
        let w = f32_slice("conv2d-bias-act", s2, l2)?;
        let biases = f32_slice("conv2d-bias-act", s3, l3)?;
        let u = self.whole;
        let b = l1.shape().dims()[0];
        let (rows, c_out) = (u.rows(), self.c_out);
        if w.len() != c_out * rows || biases.len() != c_out || x.len() != b * u.c * u.h * u.w {
            candle_core::bail!(
                "conv2d-bias-act: input {:?}, kernel {:?} and {} biases do not fit the convolution",
                l1.shape(),
                l2.shape(),
                biases.len()
            );
        }
        let relu = self.relu;
        let out = conv_forward(u, self.chunk(), c_out, x, w, b, |r, src, dst| {
            let bias = biases[r];
            if relu {
                dst.iter_mut().zip(src).for_each(|(d, &v)| *d = (v + bias).max(0.0));
            } else {
                dst.iter_mut().zip(src).for_each(|(d, &v)| *d = v + bias);
            }
        });
        let (ho, wo) = u.out();
        Ok((CpuStorage::F32(out), Shape::from((b, c_out, ho, wo))))
    }

    fn bwd(
        &self,
        x: &Tensor,
        kernel: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let g = if self.relu {
            // candle's ReLU passes the gradient where the pre-activation is
            // >= 0 (an output of 0 can be either side): recompute it.
            let linear = ConvBiasAct { relu: false, ..*self };
            let pre = x.apply_op3_no_bwd(kernel, bias, &linear)?;
            (grad * pre.ge(0f64)?.to_dtype(grad.dtype())?)?
        } else {
            grad.clone()
        };
        let dbias = g.sum((0, 2, 3))?;
        let conv = ChunkedConv {
            whole: self.whole,
            c_out: self.c_out,
        };
        let (dx, dkernel) = candle_core::CustomOp2::bwd(&conv, x, kernel, res, &g)?;
        Ok((dx, dkernel, Some(dbias)))
    }
}

/// Inference: the convolution of `x` by `weight` [C_out, C, k, k] plus
/// `bias` [C_out], then ReLU when `relu`, in one pass per output chunk
/// (`ConvBiasAct`; gradients reach x, the weight and the bias, though
/// training the convolution itself is faster on [`conv2d`]). Shapes the
/// fast path does not take, and
/// the candle kernels, run candle's `conv2d` and the bias and ReLU as
/// separate ops.
pub fn conv2d_bias_act(
    x: &Tensor,
    weight: &Tensor,
    bias: &Tensor,
    stride: usize,
    padding: usize,
    relu: bool,
) -> Result<Tensor> {
    let c_out = weight.dims4()?.0;
    let fast = match fast_unfolding(x, weight, stride, padding)? {
        Some(u) if kernels() == Kernels::Fast && bias.elem_count() == c_out => Some(u),
        _ => None,
    };
    let Some(whole) = fast else {
        return add_bias_act(&x.conv2d(weight, padding, stride, 1, 1)?, bias, relu);
    };
    let op = ConvBiasAct { whole, c_out, relu };
    x.contiguous()?.apply_op3(
        &weight.reshape((c_out, whole.rows()))?.contiguous()?,
        &bias.flatten_all()?.contiguous()?,
        op,
    )
}

/// `y` [B, C, H, W] plus `bias` [C], then ReLU when `relu`, as separate
/// candle ops (the unfused path of [`conv2d_bias_act`]).
fn add_bias_act(y: &Tensor, bias: &Tensor, relu: bool) -> Result<Tensor> {
    let y = y.broadcast_add(&bias.reshape((1, (), 1, 1))?)?;
    if relu { y.relu() } else { Ok(y) }
}

/// A candle `Conv2d` module (square stride, no dilation or groups; its
/// own bias ignored) at inference with `bias` and the optional ReLU fused
/// ([`conv2d_bias_act`]).
pub fn forward_bias_act(conv: &candle_nn::Conv2d, bias: &Tensor, x: &Tensor, relu: bool) -> Result<Tensor> {
    let cfg = conv.config();
    if cfg.dilation != 1 || cfg.groups != 1 {
        use candle_core::Module;
        return add_bias_act(&conv.forward(x)?, bias, relu);
    }
    conv2d_bias_act(x, conv.weight(), bias, cfg.stride, cfg.padding, relu)
}

/// A candle `Conv2d` module's forward on the selected path (bias added when it has one).
pub fn forward(conv: &candle_nn::Conv2d, x: &Tensor) -> Result<Tensor> {
    use candle_core::Module;
    let cfg = conv.config();
    let (_, _, kh, kw) = conv.weight().dims4()?;
    // candle's 1x1, stride-1 convolution is already a plain gemm.
    let pointwise = kh == 1 && kw == 1 && cfg.stride == 1 && cfg.padding == 0;
    if kernels() == Kernels::Candle || pointwise || cfg.dilation != 1 || cfg.groups != 1 {
        return conv.forward(x);
    }
    let y = conv2d(x, conv.weight(), cfg.stride, cfg.padding)?;
    match conv.bias() {
        None => Ok(y),
        Some(b) => y.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    use crate::test_support::{max_abs_diff as max_diff, relative_diff};

    /// (batch, c_in, c_out, h, w, k, stride, padding).
    type Case = (usize, usize, usize, usize, usize, usize, usize, usize);

    /// `fast` against candle's `conv2d` on `case`: the forward within
    /// `forward_tol`, and both gradients of the same upstream gradient
    /// through both paths accepted by `gradients_agree(fast, reference)`.
    fn check_against_candle(
        fast: fn(&Tensor, &Tensor, usize, usize) -> Result<Tensor>,
        case: Case,
        forward_tol: f32,
        gradients_agree: impl Fn(&Tensor, &Tensor) -> bool,
    ) {
        let dev = Device::Cpu;
        let (b, ci, co, h, w, k, s, p) = case;
        let x = Var::from_tensor(&Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev).unwrap()).unwrap();
        let wt = Var::from_tensor(&Tensor::randn(0f32, 0.3, (co, ci, k, k), &dev).unwrap()).unwrap();
        let out = fast(x.as_tensor(), wt.as_tensor(), s, p).unwrap();
        let reference = x.as_tensor().conv2d(wt.as_tensor(), p, s, 1, 1).unwrap();
        assert_eq!(out.dims(), reference.dims());
        assert!(max_diff(&out, &reference) < forward_tol, "forward {case:?}");
        let g = Tensor::randn(0f32, 1.0, out.dims(), &dev).unwrap();
        let gf = (out * &g).unwrap().sum_all().unwrap().backward().unwrap();
        let gr = (reference * &g).unwrap().sum_all().unwrap().backward().unwrap();
        for v in [&x, &wt] {
            assert!(
                gradients_agree(gf.get(v).unwrap(), gr.get(v).unwrap()),
                "gradient {case:?}"
            );
        }
    }

    #[test]
    fn im2col_gemm_equals_candles_conv2d_forward_and_gradients() {
        // (batch, c_in, c_out, h, w, k, stride, padding): odd sizes, strides,
        // 1x1 and 5x5 kernels (candle's own backward fails when a strided
        // convolution has one odd and one even side, so the reference
        // cases avoid that; the fast path has no such limit).
        let cases = [
            (2, 3, 5, 9, 13, 3, 1, 1),
            (1, 4, 6, 10, 12, 3, 2, 1),
            (3, 2, 4, 7, 7, 5, 1, 2),
            (2, 6, 3, 8, 6, 1, 1, 0),
            (1, 5, 7, 11, 11, 3, 3, 0),
        ];
        for case in cases {
            check_against_candle(conv2d, case, 1e-4, |a, r| max_diff(a, r) < 1e-3);
        }
    }

    #[test]
    fn the_chunked_training_op_equals_candles_conv2d_forward_and_gradients() {
        // Unfoldings over 4 MB (the chunked op): several chunks per sample, strides 1 and 2.
        for (b, ci, co, h, w, k, s, p) in [(2, 64, 8, 70, 66, 3, 1, 1), (3, 48, 5, 91, 85, 3, 2, 1)] {
            let (ho, wo) = Unfold::all(ci, h, w, k, s, p).out();
            assert!(
                b * ci * k * k * ho * wo > 2 * TRAIN_CHUNK_FLOATS,
                "case {:?} is chunked",
                (b, ci, h, w)
            );
            check_against_candle(conv2d, (b, ci, co, h, w, k, s, p), 1e-3, |a, r| {
                // Kernel gradients sum ~10^5 products: relative tolerance.
                relative_diff(a, r) < 1e-4
            });
        }
    }

    #[test]
    fn the_fused_inference_op_equals_candles_conv2d_plus_bias_and_relu() {
        let dev = Device::Cpu;
        // Odd sizes, strides 1-3, 1x1 to 5x5, several chunks per sample, pointwise.
        // The last three: several chunks, the last one partial, chunk edges
        // inside output rows.
        let cases: [Case; 10] = [
            (2, 3, 5, 9, 13, 3, 1, 1),
            (1, 4, 6, 10, 11, 3, 2, 1),
            (3, 2, 3, 7, 5, 5, 3, 2),
            (2, 32, 16, 40, 72, 3, 1, 1),
            (2, 6, 4, 33, 65, 1, 1, 0),
            (2, 5, 7, 9, 31, 1, 2, 0),
            (1, 8, 3, 6, 6, 3, 1, 0),
            (1, 64, 5, 37, 29, 3, 1, 1),
            (2, 40, 3, 61, 47, 3, 2, 1),
            (1, 20, 4, 70, 66, 5, 1, 2),
        ];
        for (b, ci, co, h, w, k, s, p) in cases {
            let x = Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev).unwrap();
            let weight = Tensor::randn(0f32, 0.3, (co, ci, k, k), &dev).unwrap();
            let bias = Tensor::randn(0f32, 0.5, co, &dev).unwrap();
            for relu in [false, true] {
                let ours = conv2d_bias_act(&x, &weight, &bias, s, p, relu).unwrap();
                let want = x
                    .conv2d(&weight, p, s, 1, 1)
                    .unwrap()
                    .broadcast_add(&bias.reshape((1, co, 1, 1)).unwrap())
                    .unwrap();
                let want = if relu { want.relu().unwrap() } else { want };
                assert_eq!(ours.dims(), want.dims());
                let d = max_diff(&ours, &want);
                assert!(d < 1e-4, "{:?} relu {relu}: {d}", (b, ci, co, h, w, k, s, p));
            }
        }
        // Gradients of x, the weight and the bias (a frozen base's codec
        // trains through this path), pointwise at batch 2 among them, and an
        // all-zero input with zero bias: every pre-activation exactly 0,
        // where candle's ReLU passes the gradient.
        for (b, ci, co, h, w, k, s, p) in [
            (2, 3, 5, 9, 13, 3, 1, 1),
            (2, 6, 4, 33, 65, 1, 1, 0),
            (2, 40, 3, 61, 47, 3, 2, 1),
        ] {
            for zero in [false, true] {
                let scale = if zero { 0.0 } else { 1.0 };
                let x = Var::from_tensor(&(Tensor::randn(0f32, 1.0, (b, ci, h, w), &dev).unwrap() * scale).unwrap())
                    .unwrap();
                let weight = Var::from_tensor(&Tensor::randn(0f32, 0.3, (co, ci, k, k), &dev).unwrap()).unwrap();
                let bias = Var::from_tensor(&(Tensor::randn(0f32, 0.5, co, &dev).unwrap() * scale).unwrap()).unwrap();
                let up = Tensor::randn(
                    0f32,
                    1.0,
                    (b, co, (h + 2 * p - k) / s + 1, (w + 2 * p - k) / s + 1),
                    &dev,
                )
                .unwrap();
                let ours = conv2d_bias_act(x.as_tensor(), weight.as_tensor(), bias.as_tensor(), s, p, true).unwrap();
                let want = x
                    .as_tensor()
                    .conv2d(weight.as_tensor(), p, s, 1, 1)
                    .unwrap()
                    .broadcast_add(&bias.as_tensor().reshape((1, co, 1, 1)).unwrap())
                    .unwrap()
                    .relu()
                    .unwrap();
                let g_ours = (&ours * &up).unwrap().sum_all().unwrap().backward().unwrap();
                let g_want = (&want * &up).unwrap().sum_all().unwrap().backward().unwrap();
                for (name, v) in [("x", &x), ("weight", &weight), ("bias", &bias)] {
                    let (a, r) = (g_ours.get(v.as_tensor()).unwrap(), g_want.get(v.as_tensor()).unwrap());
                    let d = relative_diff(a, r);
                    assert!(
                        d < 1e-4,
                        "{:?} zero {zero}: gradient of {name} differs by {d}",
                        (b, ci, co, h, w, k, s, p)
                    );
                }
            }
        }
        // A bias of the wrong length: candle's ops decide (and refuse).
        let x = Tensor::randn(0f32, 1.0, (1, 2, 5, 5), &dev).unwrap();
        let weight = Tensor::randn(0f32, 1.0, (3, 2, 3, 3), &dev).unwrap();
        assert!(conv2d_bias_act(&x, &weight, &Tensor::zeros(4, DType::F32, &dev).unwrap(), 1, 1, true).is_err());
    }

    #[test]
    fn other_shapes_and_dtypes_fall_back_or_fail_with_the_op_named() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (1, 2, 5, 5), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap();
        let w = Tensor::randn(0f32, 1.0, (3, 2, 3, 3), &dev)
            .unwrap()
            .to_dtype(candle_core::DType::F64)
            .unwrap();
        // f64 goes to candle's conv2d.
        assert_eq!(conv2d(&x, &w, 1, 1).unwrap().dims(), &[1, 3, 5, 5]);
        let bad = Im2Col(Unfold::all(2, 5, 5, 3, 1, 1));
        let err = x.apply_op1_no_bwd(&bad).unwrap_err().to_string();
        assert!(err.contains("im2col: only f32"), "{err}");
    }
}
