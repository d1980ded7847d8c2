//! The MLP: tanh or ReLU hidden layers, linear output.

use crate::kernels::{
    add_row_sums, fill_columns, gemm, gemm_mat, relu_backward_inplace, relu_inplace,
    tanh_backward_inplace, tanh_inplace, MatRef,
};
use crate::{Mat, Vector};
use rand::Rng;
use rand_distr::StandardNormal;

/// Columns per block in [`Mlp::forward`]: a 64-wide hidden activation block is then
/// 64 KiB, so the working set stays in L2 whatever the batch size.
const FORWARD_BLOCK: usize = 256;

type Scratch = std::cell::RefCell<Vec<f32>>;

thread_local! {
    /// [`Mlp::forward`]'s two ping-pong activation blocks (`2 × widest × FORWARD_BLOCK`
    /// floats, 128 KiB for 64-wide nets), kept per thread between calls.
    static FORWARD_SCRATCH: Scratch = const { Scratch::new(Vec::new()) };
    /// [`Mlp::backward`]'s two ping-pong gradient buffers (`2 × widest × batch` floats,
    /// 2 MiB for 64-wide nets at batch 4096), kept per thread between calls.
    static BACKWARD_SCRATCH: Scratch = const { Scratch::new(Vec::new()) };
}

/// Scratch larger than this (in floats, i.e. 64 MiB) is freed after use, not kept.
const MAX_KEPT_SCRATCH: usize = 1 << 24;

/// Runs `f` on this thread's `cell` (or on a fresh buffer if it is already in use).
fn with_scratch(cell: &'static std::thread::LocalKey<Scratch>, f: &mut dyn FnMut(&mut Vec<f32>)) {
    cell.with(|c| match c.try_borrow_mut() {
        Ok(mut scratch) => {
            f(&mut scratch);
            if scratch.len() > MAX_KEPT_SCRATCH {
                *scratch = Vec::new();
            }
        }
        Err(_) => f(&mut Vec::new()),
    });
}

/// Gives `m` the shape `rows × cols`, reusing its allocation (contents unspecified).
fn reshape_reusing(m: &mut Mat, rows: usize, cols: usize) {
    if m.shape() != (rows, cols) {
        let mut data: Vec<f32> = std::mem::replace(m, Mat::zeros(0, 0)).data.into();
        data.resize(rows * cols, 0.0);
        *m = Mat::from_vec(rows, cols, data);
    }
}

/// Parameters that do not fit the layer sizes they claim.
#[derive(Debug, thiserror::Error)]
#[error("MLP shape error: {0}")]
pub struct ShapeError(pub String);

/// The nonlinearity of an [`Mlp`]'s hidden layers (the output layer is always linear).
///
/// Tanh is what POLYC's policy, value and Lyapunov nets use, and the only one the sound
/// certifier's forward-error bound of a deployed policy handles, so it is the default.
/// ReLU is for the learner-side nets of the off-policy algorithms (SAC's Q-nets, LAC's
/// Lyapunov critic), which Stable-Baselines3 and the LAC authors build with ReLU; the
/// certifier bounds LAC's critic as a candidate (`--candidate lac`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, Default)]
pub enum Activation {
    /// tanh, evaluated with a vectorised rational approximation (|error| < 1e-6) by
    /// [`Mlp::forward`] and exactly by [`Mlp::forward_f64`].
    #[default]
    Tanh,
    /// max(0, x), exact everywhere.
    Relu,
}

/// A multi-layer perceptron `x ↦ W_n·σ(… σ(W_1·x + b_1) …) + b_n`, with σ = tanh or
/// ReLU (see [`Activation`]).
#[derive(Clone, Debug, PartialEq)]
pub struct Mlp {
    /// `weights[i]` has shape `sizes[i+1] × sizes[i]`.
    pub weights: Vec<Mat>,
    /// `biases[i]` has length `sizes[i+1]`.
    pub biases: Vec<Vector>,
    /// The hidden layers' nonlinearity. Not part of the flat parameter layout
    /// ([`Mlp::to_flat`]): whoever stores a net stores this next to its sizes.
    pub activation: Activation,
}

/// What a training forward pass keeps for the backward pass: the input and every
/// layer's post-activation output (the last one is the linear output).
#[derive(Clone, Debug, Default)]
pub struct Tape {
    pub activations: Vec<Mat>,
}

/// Gradients with the same shapes as an [`Mlp`]'s parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct MlpGrads {
    pub weights: Vec<Mat>,
    pub biases: Vec<Vector>,
}

impl Mlp {
    /// A new MLP with layer sizes `sizes` (input, hidden…, output). Hidden layers use
    /// orthogonal init with gain √2; the output layer's weights are scaled by
    /// `output_gain` (0.01 for a policy mean, 1.0 for value / critic nets, as in CleanRL).
    /// Biases start at zero.
    ///
    /// Orthogonal init follows `torch.nn.init.orthogonal_`: draw an `m × n` standard
    /// Gaussian matrix (transposed first if it is wide, so it is tall), take its thin QR
    /// decomposition `G = Q·R` (in f64), flip the sign of each column of `Q` whose `R`
    /// diagonal entry is negative (so `Q` is uniformly distributed, not biased by the QR
    /// sign convention), transpose back if needed and multiply by the gain. A weight
    /// matrix thus has orthonormal columns (tall or square) or orthonormal rows (wide),
    /// times the gain.
    ///
    /// Panics if `sizes` has fewer than two entries or contains a zero.
    pub fn new(sizes: &[usize], output_gain: f32, rng: &mut impl Rng) -> Self {
        Self::new_with(sizes, output_gain, Activation::Tanh, rng)
    }
    /// [`Mlp::new`] with a choice of hidden-layer nonlinearity. The init is the same for
    /// both (and draws the same random numbers): √2 is also PyTorch's recommended gain
    /// for ReLU (`calculate_gain("relu")`), so orthogonal-√2 keeps a ReLU net's
    /// activations at a stable scale through depth just as it does for tanh.
    ///
    /// Panics if `sizes` has fewer than two entries or contains a zero.
    pub fn new_with(
        sizes: &[usize],
        output_gain: f32,
        activation: Activation,
        rng: &mut impl Rng,
    ) -> Self {
        check_sizes(sizes).unwrap_or_else(|e| panic!("Mlp::new: {e}"));
        let n_layers = sizes.len() - 1;
        let mut weights = Vec::with_capacity(n_layers);
        let mut biases = Vec::with_capacity(n_layers);
        for (i, pair) in sizes.windows(2).enumerate() {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let gain = if i + 1 == n_layers {
                output_gain as f64
            } else {
                std::f64::consts::SQRT_2
            };
            weights.push(orthogonal(fan_out, fan_in, gain, rng));
            biases.push(Vector::zeros(fan_out));
        }
        Mlp {
            weights,
            biases,
            activation,
        }
    }
    /// Rebuild a tanh net from layer sizes and a flat parameter vector (layout of
    /// [`Mlp::to_flat`]).
    ///
    /// Fails if `sizes` has fewer than two entries, contains a zero, or implies a
    /// parameter count other than `flat.len()`.
    pub fn from_flat(sizes: &[usize], flat: &[f32]) -> Result<Self, ShapeError> {
        Self::from_flat_with(sizes, flat, Activation::Tanh)
    }
    /// [`Mlp::from_flat`] for a net with the given hidden-layer nonlinearity (which the
    /// flat layout does not record). Fails in the same cases.
    pub fn from_flat_with(
        sizes: &[usize],
        flat: &[f32],
        activation: Activation,
    ) -> Result<Self, ShapeError> {
        check_sizes(sizes)?;
        let expected = Self::n_params_for(sizes);
        if flat.len() != expected {
            return Err(ShapeError(format!(
                "{} parameters given, sizes {sizes:?} need {expected}",
                flat.len()
            )));
        }
        let mut weights = Vec::with_capacity(sizes.len() - 1);
        let mut biases = Vec::with_capacity(sizes.len() - 1);
        let mut rest = flat;
        for pair in sizes.windows(2) {
            let (fan_in, fan_out) = (pair[0], pair[1]);
            let (w, r) = rest.split_at(fan_in * fan_out);
            let (b, r) = r.split_at(fan_out);
            weights.push(Mat::from_column_slice(fan_out, fan_in, w));
            biases.push(Vector::from_column_slice(b));
            rest = r;
        }
        debug_assert!(rest.is_empty());
        Ok(Mlp {
            weights,
            biases,
            activation,
        })
    }
    /// All parameters, layer by layer: W_0 (column-major), b_0, W_1, b_1, …
    pub fn to_flat(&self) -> Vec<f32> {
        let mut flat = Vec::with_capacity(self.n_params());
        for s in self.param_slices() {
            flat.extend_from_slice(s);
        }
        flat
    }
    /// Layer sizes (input, hidden…, output).
    pub fn sizes(&self) -> Vec<usize> {
        let mut sizes = Vec::with_capacity(self.weights.len() + 1);
        if let Some(w) = self.weights.first() {
            sizes.push(w.ncols());
        }
        sizes.extend(self.weights.iter().map(|w| w.nrows()));
        sizes
    }
    pub fn input_dim(&self) -> usize {
        self.weights.first().map_or(0, |w| w.ncols())
    }
    pub fn output_dim(&self) -> usize {
        self.weights.last().map_or(0, |w| w.nrows())
    }
    pub fn n_params(&self) -> usize {
        self.weights.iter().map(|w| w.len()).sum::<usize>()
            + self.biases.iter().map(|b| b.len()).sum::<usize>()
    }
    /// Parameter count of an MLP with layer sizes `sizes` (`Σ in·out + out`).
    pub fn n_params_for(sizes: &[usize]) -> usize {
        sizes.windows(2).map(|p| p[0] * p[1] + p[1]).sum()
    }
    /// Number of affine layers (`sizes().len() - 1`).
    pub fn n_layers(&self) -> usize {
        self.weights.len()
    }
    /// Inference: `x` is `input_dim × batch`; returns `output_dim × batch`.
    ///
    /// Each layer is one GEMM into a buffer pre-filled with the bias, followed on hidden
    /// layers by an in-place vectorised nonlinearity: tanh as a rational approximation
    /// accurate to 1e-6 absolute, or an exact ReLU. Large batches are processed in
    /// blocks of 256 columns through two per-thread scratch buffers that stay in cache,
    /// so in steady state the only allocation is the result.
    /// Panics if `x` has the wrong number of rows.
    pub fn forward(&self, x: &Mat) -> Mat {
        self.check_input(x);
        let (n_in, n_out, batch) = (self.input_dim(), self.output_dim(), x.ncols());
        if batch == 0 || n_in == 0 || n_out == 0 {
            // Degenerate shapes: nothing to block over.
            return self.forward_train(x).0;
        }
        let mut out = Mat::zeros(n_out, batch);
        let n = self.weights.len();
        let widest = self.weights[..n - 1]
            .iter()
            .map(|w| w.nrows())
            .max()
            .unwrap_or(0);
        let half = widest * FORWARD_BLOCK.min(batch);
        let mut run = |scratch: &mut Vec<f32>| {
            if scratch.len() < 2 * half {
                scratch.resize(2 * half, 0.0);
            }
            let (mut cur, mut next) = scratch[..2 * half].split_at_mut(half);
            let x_blocks = x.as_slice().chunks(n_in * FORWARD_BLOCK);
            let out_blocks = out.as_mut_slice().chunks_mut(n_out * FORWARD_BLOCK);
            for (xb, ob) in x_blocks.zip(out_blocks) {
                let cols = xb.len() / n_in;
                let mut input = MatRef::new(xb, n_in, cols);
                for i in 0..n - 1 {
                    let rows = self.weights[i].nrows();
                    self.layer_into(i, input, &mut next[..rows * cols]);
                    std::mem::swap(&mut cur, &mut next);
                    input = MatRef::new(&cur[..rows * cols], rows, cols);
                }
                self.layer_into(n - 1, input, ob);
            }
        };
        // Per-thread scratch, so steady-state inference allocates only its result.
        with_scratch(&FORWARD_SCRATCH, &mut run);
        out
    }
    /// Reference inference in f64 with the exact `tanh` or `max(0, x)` (for checks and
    /// certification, where the 1e-6 error of [`Mlp::forward`]'s fast tanh and f32
    /// rounding matter). Same shapes and panics as [`Mlp::forward`]; much slower.
    pub fn forward_f64(&self, x: &nalgebra::DMatrix<f64>) -> nalgebra::DMatrix<f64> {
        assert!(!self.weights.is_empty(), "forward on an MLP without layers");
        assert_eq!(
            x.nrows(),
            self.input_dim(),
            "input has {} rows, the net takes {}",
            x.nrows(),
            self.input_dim()
        );
        let n = self.weights.len();
        let mut a = x.clone();
        for (i, (w, b)) in self.weights.iter().zip(&self.biases).enumerate() {
            let w = w.map(|v| v as f64);
            let b = b.map(|v| v as f64);
            let mut z = &w * &a;
            for mut col in z.column_iter_mut() {
                col += &b;
            }
            if i + 1 < n {
                match self.activation {
                    Activation::Tanh => z.apply(|v| *v = v.tanh()),
                    // Same NaN and −0.0 behaviour as the f32 kernel.
                    Activation::Relu => z.apply(|v| *v = if *v < 0.0 { 0.0 } else { *v }),
                }
            }
            a = z;
        }
        a
    }
    /// Training forward pass; keeps what [`Mlp::backward`] needs.
    ///
    /// Computes exactly what [`Mlp::forward`] computes (bit for bit).
    pub fn forward_train(&self, x: &Mat) -> (Mat, Tape) {
        let mut tape = Tape::default();
        let out = self.forward_train_into(x, &mut tape).clone();
        (out, tape)
    }
    /// [`Mlp::forward_train`] into an existing tape, reusing its buffers: once the batch
    /// size repeats, a training step's forward pass allocates nothing. Returns the output
    /// (the tape's last activation).
    pub fn forward_train_into<'t>(&self, x: &Mat, tape: &'t mut Tape) -> &'t Mat {
        self.check_input(x);
        let n = self.weights.len();
        let batch = x.ncols();
        let acts = &mut tape.activations;
        acts.truncate(n + 1);
        while acts.len() < n + 1 {
            acts.push(Mat::zeros(0, 0));
        }
        reshape_reusing(&mut acts[0], x.nrows(), batch);
        acts[0].copy_from(x);
        for i in 0..n {
            let (done, rest) = acts.split_at_mut(i + 1);
            let out = &mut rest[0];
            reshape_reusing(out, self.weights[i].nrows(), batch);
            self.layer_into(i, MatRef::of(&done[i]), out.as_mut_slice());
        }
        &acts[n]
    }
    /// Back-propagates `grad_out` (`output_dim × batch`, dLoss/dOutput) through the
    /// pass recorded in `tape`, **adding** parameter gradients into `grads`, and returns
    /// dLoss/dInput (`input_dim × batch`).
    ///
    /// Uses the recorded post-activations `a`: tanh' = 1 − a², and for ReLU the gradient
    /// passes where a > 0 (the subgradient 0 at the kink, as in PyTorch). Panics if the
    /// tape, `grad_out` or `grads` do not match this net's shapes.
    ///
    /// The returned input gradient is what SAC's actor loss needs from a Q-net (dQ/da,
    /// with the action one of the Q-net's inputs) and what a Lyapunov decrease condition
    /// needs from its critic (dV/ds).
    pub fn backward(&self, tape: &Tape, grad_out: &Mat, grads: &mut MlpGrads) -> Mat {
        let n = self.weights.len();
        assert!(n > 0, "backward on an MLP without layers");
        assert_eq!(
            tape.activations.len(),
            n + 1,
            "tape has {} activations, the net needs {}",
            tape.activations.len(),
            n + 1
        );
        let batch = tape.activations[0].ncols();
        assert_eq!(
            grad_out.shape(),
            (self.output_dim(), batch),
            "grad_out has the wrong shape"
        );
        assert_eq!(
            grads.weights.len(),
            n,
            "grads have the wrong number of layers"
        );
        assert_eq!(
            grads.biases.len(),
            n,
            "grads have the wrong number of layers"
        );
        let mut dx = Mat::zeros(self.input_dim(), batch);
        // Intermediate gradients ping-pong between two halves of a per-thread scratch.
        let widest = self.weights[1..]
            .iter()
            .map(|w| w.ncols())
            .max()
            .unwrap_or(0);
        let half = widest * batch;
        let mut run = |scratch: &mut Vec<f32>| {
            if scratch.len() < 2 * half {
                scratch.resize(2 * half, 0.0);
            }
            let (buf_a, buf_b) = scratch[..2 * half].split_at_mut(half);
            // Where dLoss/d(pre-activation of the current layer) lives: None = grad_out.
            let mut in_a: Option<bool> = None;
            for i in (0..n).rev() {
                let w = &self.weights[i];
                let (rows_out, rows_in) = w.shape();
                let a_in = &tape.activations[i];
                assert_eq!(
                    a_in.shape(),
                    (rows_in, batch),
                    "tape activation {i} has the wrong shape"
                );
                assert_eq!(
                    grads.weights[i].shape(),
                    w.shape(),
                    "grad of W_{i} has the wrong shape"
                );
                let (g, dst): (&[f32], &mut [f32]) = match in_a {
                    None => (grad_out.as_slice(), &mut *buf_a),
                    Some(true) => (&*buf_a, &mut *buf_b),
                    Some(false) => (&*buf_b, &mut *buf_a),
                };
                let g = &g[..rows_out * batch];
                let g_ref = MatRef::new(g, rows_out, batch);
                // dW_i += g · a_inᵀ
                gemm_mat(1.0, g_ref, MatRef::of(a_in).t(), 1.0, &mut grads.weights[i]);
                // db_i += Σ_columns g
                add_row_sums(g, grads.biases[i].as_mut_slice());
                // dLoss/d(a_in) = W_iᵀ · g, then through the nonlinearity that produced
                // a_in.
                let w_t = MatRef::of(w).t();
                if i == 0 {
                    gemm_mat(1.0, w_t, g_ref, 0.0, &mut dx);
                } else {
                    let d = &mut dst[..rows_in * batch];
                    gemm(1.0, w_t, g_ref, 0.0, d, rows_in);
                    match self.activation {
                        Activation::Tanh => tanh_backward_inplace(d, a_in.as_slice()),
                        Activation::Relu => relu_backward_inplace(d, a_in.as_slice()),
                    }
                    in_a = Some(!matches!(in_a, Some(true)));
                }
            }
        };
        with_scratch(&BACKWARD_SCRATCH, &mut run);
        dx
    }
    /// Zero gradients shaped like this net.
    pub fn zero_grads(&self) -> MlpGrads {
        MlpGrads {
            weights: self
                .weights
                .iter()
                .map(|w| Mat::zeros(w.nrows(), w.ncols()))
                .collect(),
            biases: self.biases.iter().map(|b| Vector::zeros(b.len())).collect(),
        }
    }
    /// Flat views of every parameter block, in [`Mlp::to_flat`] order.
    pub fn param_slices(&self) -> Vec<&[f32]> {
        self.weights
            .iter()
            .zip(&self.biases)
            .flat_map(|(w, b)| [w.as_slice(), b.as_slice()])
            .collect()
    }
    /// Mutable flat views of every parameter block, in [`Mlp::to_flat`] order.
    pub fn param_slices_mut(&mut self) -> Vec<&mut [f32]> {
        self.weights
            .iter_mut()
            .zip(self.biases.iter_mut())
            .flat_map(|(w, b)| [w.as_mut_slice(), b.as_mut_slice()])
            .collect()
    }
    /// Upper bound on the Lipschitz constant w.r.t. the Euclidean norm: the product of the
    /// layers' spectral norms (tanh and ReLU are both 1-Lipschitz, elementwise, so the
    /// bound is the same for either).
    ///
    /// Each spectral norm is the largest singular value from an SVD in f64; the product
    /// is formed in f64 and rounded *up* to f32.
    pub fn lipschitz_bound(&self) -> f32 {
        let prod: f64 = self.weights.iter().map(spectral_norm).product();
        round_up_f32(prod)
    }
    /// Moves this (target) net towards `online`: every parameter
    /// `θ_t ← (1 − τ)·θ_t + τ·θ_online` (Stable-Baselines3's `polyak_update`, which SAC
    /// and LAC apply to their target Q / Lyapunov nets after each gradient step, usually
    /// with τ = 0.005). τ = 1 copies `online` exactly and τ = 0 leaves `self` as it is.
    ///
    /// Panics if the two nets differ in layer sizes or activation (a target net is a copy
    /// of its online net, so either is a bug), or if τ is not in [0, 1].
    pub fn polyak_toward(&mut self, online: &Mlp, tau: f32) {
        assert!(
            (0.0..=1.0).contains(&tau),
            "Mlp::polyak_toward: tau = {tau} is not in [0, 1]"
        );
        let shapes = |m: &Mlp| -> Vec<(usize, usize)> {
            let w = m.weights.iter().map(|w| w.shape());
            w.chain(m.biases.iter().map(|b| b.shape())).collect()
        };
        assert_eq!(
            shapes(self),
            shapes(online),
            "Mlp::polyak_toward: the nets' shapes differ"
        );
        assert_eq!(
            self.activation, online.activation,
            "Mlp::polyak_toward: the nets' activations differ"
        );
        let keep = 1.0 - tau;
        for (t, o) in self
            .param_slices_mut()
            .into_iter()
            .zip(online.param_slices())
        {
            for (t, &o) in t.iter_mut().zip(o) {
                *t = keep * *t + tau * o;
            }
        }
    }

    fn check_input(&self, x: &Mat) {
        assert!(!self.weights.is_empty(), "forward on an MLP without layers");
        assert_eq!(
            x.nrows(),
            self.input_dim(),
            "input has {} rows, the net takes {}",
            x.nrows(),
            self.input_dim()
        );
    }

    /// Layer `i` applied to `x`, written to `out` (`out_i × cols`): `W_i·x + b_i`, then
    /// the activation unless it is the last layer.
    fn layer_into(&self, i: usize, x: MatRef, out: &mut [f32]) {
        let w = &self.weights[i];
        let b = &self.biases[i];
        assert_eq!(b.len(), w.nrows(), "b_{i} does not match W_{i}");
        fill_columns(out, b.as_slice());
        gemm(1.0, MatRef::of(w), x, 1.0, out, w.nrows());
        if i + 1 < self.weights.len() {
            match self.activation {
                Activation::Tanh => tanh_inplace(out),
                Activation::Relu => relu_inplace(out),
            }
        }
    }
}

impl MlpGrads {
    /// Flat views in [`Mlp::to_flat`] order, for the optimiser.
    pub fn slices(&self) -> Vec<&[f32]> {
        self.weights
            .iter()
            .zip(&self.biases)
            .flat_map(|(w, b)| [w.as_slice(), b.as_slice()])
            .collect()
    }
    pub fn slices_mut(&mut self) -> Vec<&mut [f32]> {
        self.weights
            .iter_mut()
            .zip(self.biases.iter_mut())
            .flat_map(|(w, b)| [w.as_mut_slice(), b.as_mut_slice()])
            .collect()
    }
    pub fn fill_zero(&mut self) {
        for s in self.slices_mut() {
            s.fill(0.0);
        }
    }
    pub fn scale(&mut self, k: f32) {
        for s in self.slices_mut() {
            for x in s.iter_mut() {
                *x *= k;
            }
        }
    }
    /// `self += other` (e.g. to combine gradients computed on separate threads).
    /// Panics if the shapes differ.
    pub fn add_assign(&mut self, other: &MlpGrads) {
        let mine = self.slices_mut();
        let theirs = other.slices();
        assert_eq!(
            mine.len(),
            theirs.len(),
            "MlpGrads::add_assign: layer counts differ"
        );
        for (a, b) in mine.into_iter().zip(theirs) {
            assert_eq!(a.len(), b.len(), "MlpGrads::add_assign: shapes differ");
            for (x, &y) in a.iter_mut().zip(b) {
                *x += y;
            }
        }
    }
    /// All gradients as one vector, in [`Mlp::to_flat`] order.
    pub fn to_flat(&self) -> Vec<f32> {
        self.slices().concat()
    }
}

fn check_sizes(sizes: &[usize]) -> Result<(), ShapeError> {
    if sizes.len() < 2 {
        return Err(ShapeError(format!(
            "sizes {sizes:?} need at least an input and an output size"
        )));
    }
    if sizes.contains(&0) {
        return Err(ShapeError(format!("sizes {sizes:?} contain a zero")));
    }
    Ok(())
}

/// `rows × cols` with orthonormal columns (tall/square) or rows (wide), times `gain`.
fn orthogonal(rows: usize, cols: usize, gain: f64, rng: &mut impl Rng) -> Mat {
    let (tall_rows, tall_cols) = if rows >= cols {
        (rows, cols)
    } else {
        (cols, rows)
    };
    let g =
        nalgebra::DMatrix::<f64>::from_fn(tall_rows, tall_cols, |_, _| rng.sample(StandardNormal));
    let qr = g.qr();
    let r = qr.r();
    let mut q = qr.q();
    for j in 0..tall_cols {
        if r[(j, j)] < 0.0 {
            q.column_mut(j).neg_mut();
        }
    }
    let q = if rows >= cols { q } else { q.transpose() };
    q.map(|v| (v * gain) as f32)
}

/// Largest singular value of `w`, in f64.
fn spectral_norm(w: &Mat) -> f64 {
    if w.is_empty() {
        return 0.0;
    }
    let w64 = w.map(|v| v as f64);
    w64.singular_values().max()
}

/// The smallest f32 that is ≥ `x` (for finite non-negative `x`; others pass through).
fn round_up_f32(x: f64) -> f32 {
    let y = x as f32;
    if y.is_finite() && (y as f64) < x {
        if y >= 0.0 {
            f32::from_bits(y.to_bits() + 1)
        } else {
            f32::from_bits(y.to_bits() - 1)
        }
    } else {
        y
    }
}
