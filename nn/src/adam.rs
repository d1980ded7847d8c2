//! Adam and global-norm gradient clipping over lists of flat parameter slices.

/// Adam (Kingma & Ba) with bias correction, as in PyTorch (`eps` added outside the sqrt).
///
/// Per parameter, with `t` the 1-based step count:
/// `m ← β₁m + (1−β₁)g`, `v ← β₂v + (1−β₂)g²`,
/// `p ← p − lr · (m / (1−β₁ᵗ)) / (√(v / (1−β₂ᵗ)) + ε)`.
#[derive(Clone, Debug, PartialEq)]
pub struct Adam {
    /// Learning rate; may be changed between steps (annealing).
    pub lr: f32,
    pub beta1: f32,
    pub beta2: f32,
    pub eps: f32,
    /// Moment estimates and step count; checkpointed so `--resume` continues exactly.
    pub state: AdamState,
}

/// The optimiser's resumable state.
#[derive(Clone, Debug, PartialEq, Default)]
pub struct AdamState {
    pub step: u64,
    pub m: Vec<f32>,
    pub v: Vec<f32>,
}

impl Adam {
    /// Adam for `n_params` parameters, β = (0.9, 0.999), ε = 1e-5 (PPO's usual choice).
    pub fn new(n_params: usize, lr: f32) -> Self {
        Adam {
            lr,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-5,
            state: AdamState {
                step: 0,
                m: vec![0.0; n_params],
                v: vec![0.0; n_params],
            },
        }
    }
    /// One update. `params` and `grads` are matching lists of slices whose total length
    /// is `n_params`; panics on a length mismatch (a programming error, not bad input).
    ///
    /// The slices are walked in order over the flat `m` / `v` buffers, so the same list
    /// order must be used on every step (e.g. [`crate::Mlp::param_slices_mut`] followed
    /// by a log-std vector).
    pub fn step(&mut self, params: &mut [&mut [f32]], grads: &[&[f32]]) {
        assert_eq!(
            params.len(),
            grads.len(),
            "Adam::step: {} parameter slices but {} gradient slices",
            params.len(),
            grads.len()
        );
        let total: usize = params.iter().map(|p| p.len()).sum();
        let st = &mut self.state;
        assert_eq!(st.m.len(), st.v.len(), "Adam::step: m and v lengths differ");
        assert_eq!(
            total,
            st.m.len(),
            "Adam::step: {total} parameters given, the optimiser holds {}",
            st.m.len()
        );
        st.step += 1;
        let t = st.step as f64;
        let (b1, b2) = (self.beta1, self.beta2);
        let bc1 = 1.0 - (b1 as f64).powf(t);
        let bc2 = 1.0 - (b2 as f64).powf(t);
        // p -= (lr / bc1) · m / (√v / √bc2 + ε), PyTorch's arrangement.
        let step_size = (self.lr as f64 / bc1) as f32;
        let inv_sqrt_bc2 = (1.0 / bc2.sqrt()) as f32;
        let eps = self.eps;
        let mut off = 0;
        for (p, g) in params.iter_mut().zip(grads) {
            assert_eq!(
                p.len(),
                g.len(),
                "Adam::step: a parameter slice of {} has a gradient slice of {}",
                p.len(),
                g.len()
            );
            let n = p.len();
            let m = &mut st.m[off..off + n];
            let v = &mut st.v[off..off + n];
            for (((p, &g), m), v) in p.iter_mut().zip(g.iter()).zip(m).zip(v) {
                *m = b1 * *m + (1.0 - b1) * g;
                *v = b2 * *v + (1.0 - b2) * g * g;
                *p -= step_size * *m / (v.sqrt() * inv_sqrt_bc2 + eps);
            }
            off += n;
        }
    }
}

/// √(Σ g²) over all slices.
///
/// Accumulated in f64.
pub fn global_norm(grads: &[&[f32]]) -> f32 {
    let sum: f64 = grads
        .iter()
        .flat_map(|s| s.iter())
        .map(|&g| (g as f64) * (g as f64))
        .sum();
    sum.sqrt() as f32
}

/// Scales all slices so their global norm is at most `max_norm`; returns the norm before
/// clipping. Non-finite norms leave the gradients untouched and are returned as is, so the
/// caller can skip the step.
///
/// Like `torch.nn.utils.clip_grad_norm_`, the scale is `max_norm / (norm + 1e-6)` and is
/// applied only when it is below 1, so gradients already within the limit are untouched.
pub fn clip_global_norm(grads: &mut [&mut [f32]], max_norm: f32) -> f32 {
    let norm = {
        let views: Vec<&[f32]> = grads.iter().map(|s| &**s).collect();
        global_norm(&views)
    };
    if !norm.is_finite() {
        return norm;
    }
    let coef = max_norm / (norm + 1e-6);
    if coef < 1.0 {
        for s in grads.iter_mut() {
            for g in s.iter_mut() {
                *g *= coef;
            }
        }
    }
    norm
}
