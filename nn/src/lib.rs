//! Small multi-layer perceptrons for polyc, written on nalgebra.
//!
//! What it is for: the policy mean, the value net V^r and the Lyapunov critic V_θ of
//! POLYC are all 64×64 tanh MLPs. At that size a deep-learning framework's dispatch
//! overhead would dominate, so the maths is ours: batched forward and backward passes as
//! dense matrix products (with the input gradient too, which SAC's actor loss needs from
//! its Q-nets), Adam, global-norm gradient clipping and a diagonal Gaussian policy head
//! with a state-independent log-std. The off-policy algorithms (SAC, LAC) add three
//! things: ReLU hidden layers ([`Activation::Relu`]) for their learner-side Q and
//! Lyapunov nets (policies certified by the sound certifier stay tanh, the default),
//! Polyak-averaged target copies ([`Mlp::polyak_toward`]) and the tanh-squashed Gaussian
//! head with a state-dependent log-std ([`squashed`]).
//!
//! Key design decision: a batch is a matrix whose **columns are samples**
//! (`features × batch`, column-major, so one sample is contiguous in memory). Every
//! layer is then one `W·X + b` GEMM, handed straight to `matrixmultiply` (whose strided
//! interface also gives the backward pass its transposed products without copies), and
//! tanh is a vectorised rational approximation (|error| < 1e-6).
//! Parameters are plain `f32` matrices; optimisers see them as a list of flat slices so
//! the same `Adam` drives an MLP, a log-std vector, or both at once.
//!
//! What it deliberately is not: a general autodiff library (gradients are written by
//! hand for exactly the layers we use and checked against finite differences in tests),
//! nor a wire or file format: turning nets into `proto` messages and back is
//! `polyc-runfiles`' job, so the maths builds and tests without the protocol.

mod adam;
mod gaussian;
mod kernels;
mod mlp;
pub mod squashed;

pub use adam::{clip_global_norm, global_norm, Adam, AdamState};
pub use gaussian::DiagGaussian;
pub use mlp::{Activation, Mlp, MlpGrads, ShapeError, Tape};
pub use squashed::{SquashedGaussian, SquashedSample};

/// A batch: `features × batch`, one sample per column.
pub type Mat = nalgebra::DMatrix<f32>;
/// A column vector (biases, log-std, per-sample scalars).
pub type Vector = nalgebra::DVector<f32>;

mod norm;
mod policy;

pub use norm::RunningNorm;
pub use policy::{Critic, Policy, SquashedPolicy};
