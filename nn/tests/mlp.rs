//! MLP tests: finite-difference gradient checks (parameters and inputs, tanh and ReLU),
//! flat layout, init, Lipschitz bound, Polyak averaging.

use nalgebra::DMatrix;
use polyc_nn::{Activation, Mat, Mlp};
use proptest::prelude::*;
use rand::{rngs::StdRng, Rng, SeedableRng};

type M64 = DMatrix<f64>;

fn random_mat(rows: usize, cols: usize, scale: f32, rng: &mut StdRng) -> Mat {
    Mat::from_fn(rows, cols, |_, _| rng.gen_range(-scale..scale))
}

/// A net with non-trivial biases and a well-spread output layer, so every gradient entry
/// is exercised (fresh nets have zero biases and a tiny output gain).
fn random_net(sizes: &[usize], rng: &mut StdRng) -> Mlp {
    random_net_with(sizes, Activation::Tanh, rng)
}

fn random_net_with(sizes: &[usize], activation: Activation, rng: &mut StdRng) -> Mlp {
    let mut net = Mlp::new_with(sizes, 1.0, activation, rng);
    for b in &mut net.biases {
        for v in b.iter_mut() {
            *v = rng.gen_range(-0.5..0.5);
        }
    }
    net
}

/// The exact nonlinearity, in f64.
fn act64(activation: Activation, v: f64) -> f64 {
    match activation {
        Activation::Tanh => v.tanh(),
        Activation::Relu => v.max(0.0),
    }
}

/// Reference forward pass in f64 with the exact tanh, on flat f64 parameters.
fn forward64(sizes: &[usize], flat: &[f64], x: &M64) -> M64 {
    forward64_with(sizes, flat, x, Activation::Tanh)
}

/// Reference forward pass in f64 with the exact nonlinearity, on flat f64 parameters.
fn forward64_with(sizes: &[usize], flat: &[f64], x: &M64, activation: Activation) -> M64 {
    let mut a = x.clone();
    let mut off = 0;
    let n = sizes.len() - 1;
    for (i, p) in sizes.windows(2).enumerate() {
        let (fi, fo) = (p[0], p[1]);
        let w = M64::from_column_slice(fo, fi, &flat[off..off + fi * fo]);
        off += fi * fo;
        let b = nalgebra::DVector::<f64>::from_column_slice(&flat[off..off + fo]);
        off += fo;
        let mut z = &w * &a;
        for mut col in z.column_iter_mut() {
            col += &b;
        }
        if i + 1 < n {
            z.apply(|v| *v = act64(activation, *v));
        }
        a = z;
    }
    a
}

/// Every hidden layer's pre-activation `W·a + b` for input `x`, in f64.
fn hidden_pre_activations(net: &Mlp, x: &M64) -> Vec<M64> {
    let mut a = x.clone();
    let mut pre = Vec::new();
    for (w, b) in net.weights.iter().zip(&net.biases).take(net.n_layers() - 1) {
        let mut z = to64(w) * &a;
        for mut col in z.column_iter_mut() {
            col += &b.map(|v| v as f64);
        }
        a = z.map(|v| act64(net.activation, v));
        pre.push(z);
    }
    pre
}

/// How far from ReLU's kink every hidden pre-activation must be for a ReLU gradient
/// check. Central differences with step 1e-6 move a pre-activation by about 1e-6·|x|
/// (or 1e-6 for a bias), far less than this, so no difference quotient straddles a kink
/// and the piecewise-linear net is smooth wherever it is probed.
const KINK_MARGIN: f64 = 1e-3;

/// `batch` inputs (entries uniform in ±`scale`) none of whose hidden pre-activations is
/// within [`KINK_MARGIN`] of 0: each column is redrawn until it is clear of every kink.
fn kink_free_inputs(net: &Mlp, batch: usize, scale: f32, rng: &mut StdRng) -> Mat {
    let mut x = Mat::zeros(net.input_dim(), batch);
    for j in 0..batch {
        let mut tries = 0;
        loop {
            let col = random_mat(net.input_dim(), 1, scale, rng);
            let clearance = hidden_pre_activations(net, &to64(&col))
                .iter()
                .flat_map(|z| z.iter().map(|v| v.abs()).collect::<Vec<_>>())
                .fold(f64::INFINITY, f64::min);
            if clearance >= KINK_MARGIN {
                x.set_column(j, &col.column(0));
                break;
            }
            tries += 1;
            assert!(tries < 1000, "no kink-free input found");
        }
    }
    x
}

fn to64(m: &Mat) -> M64 {
    m.map(|v| v as f64)
}

fn loss64(sizes: &[usize], flat: &[f64], x: &M64, c: &M64, activation: Activation) -> f64 {
    forward64_with(sizes, flat, x, activation)
        .component_mul(c)
        .sum()
}

/// Asserts `got ≈ want` entrywise with a tolerance relative to each entry and to the
/// largest entry (f32 backward vs exact f64 reference).
fn assert_close(got: &[f32], want: &[f64], what: &str) {
    assert_eq!(got.len(), want.len(), "{what}: lengths");
    let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for (k, (&g, &w)) in got.iter().zip(want).enumerate() {
        let tol = 2e-3 * w.abs() + 1e-4 * scale + 1e-6;
        assert!(
            (g as f64 - w).abs() <= tol,
            "{what}[{k}]: analytic {g}, finite difference {w} (tol {tol})"
        );
    }
}

/// A net, an input batch and loss weights `c` (the loss is `Σ c ⊙ net(x)`). ReLU nets
/// get inputs clear of every kink (see [`KINK_MARGIN`]).
fn grad_case(sizes: &[usize], batch: usize, seed: u64, act: Activation) -> (Mlp, Mat, Mat) {
    let mut rng = StdRng::seed_from_u64(seed);
    let net = random_net_with(sizes, act, &mut rng);
    let x = match act {
        Activation::Tanh => random_mat(sizes[0], batch, 1.5, &mut rng),
        Activation::Relu => kink_free_inputs(&net, batch, 1.5, &mut rng),
    };
    let c = random_mat(*sizes.last().unwrap(), batch, 1.0, &mut rng);
    (net, x, c)
}

/// `backward`'s results for the loss `Σ c ⊙ net(x)`, after checking that the training
/// forward pass is the inference one.
fn analytic_grads(net: &Mlp, x: &Mat, c: &Mat) -> (Vec<f32>, Mat) {
    let (out, tape) = net.forward_train(x);
    assert_eq!(out, net.forward(x), "forward_train and forward disagree");
    let mut grads = net.zero_grads();
    let dx = net.backward(&tape, c, &mut grads);
    assert_eq!(dx.shape(), x.shape());
    (grads.to_flat(), dx)
}

const FD_STEP: f64 = 1e-6;

/// dLoss/dParameters from `backward` against central differences of the f64 reference.
fn check_param_grads(net: &Mlp, x: &Mat, c: &Mat) {
    let (analytic, _) = analytic_grads(net, x, c);
    let sizes = net.sizes();
    let flat: Vec<f64> = net.to_flat().iter().map(|&v| v as f64).collect();
    let (x64, c64) = (to64(x), to64(c));
    let h = FD_STEP;
    let mut fd = vec![0.0; flat.len()];
    let mut p = flat.clone();
    for k in 0..flat.len() {
        p[k] = flat[k] + h;
        let lp = loss64(&sizes, &p, &x64, &c64, net.activation);
        p[k] = flat[k] - h;
        let lm = loss64(&sizes, &p, &x64, &c64, net.activation);
        p[k] = flat[k];
        fd[k] = (lp - lm) / (2.0 * h);
    }
    let what = format!("dparams {:?} {sizes:?} batch {}", net.activation, x.ncols());
    assert_close(&analytic, &fd, &what);
}

/// dLoss/dInput from `backward` (what SAC's actor needs from a Q-net: dQ/da) against
/// central differences of the f64 reference.
fn check_input_grads(net: &Mlp, x: &Mat, c: &Mat) {
    let (_, dx) = analytic_grads(net, x, c);
    let sizes = net.sizes();
    let flat: Vec<f64> = net.to_flat().iter().map(|&v| v as f64).collect();
    let (x64, c64) = (to64(x), to64(c));
    let h = FD_STEP;
    let mut fdx = vec![0.0; x64.len()];
    let mut xp = x64.clone();
    for (k, slot) in fdx.iter_mut().enumerate() {
        let x0 = x64.as_slice()[k];
        xp.as_mut_slice()[k] = x0 + h;
        let lp = loss64(&sizes, &flat, &xp, &c64, net.activation);
        xp.as_mut_slice()[k] = x0 - h;
        let lm = loss64(&sizes, &flat, &xp, &c64, net.activation);
        xp.as_mut_slice()[k] = x0;
        *slot = (lp - lm) / (2.0 * h);
    }
    let what = format!("dinput {:?} {sizes:?} batch {}", net.activation, x.ncols());
    assert_close(dx.as_slice(), &fdx, &what);
}

fn grad_check(sizes: &[usize], batch: usize, seed: u64) {
    grad_check_with(sizes, batch, seed, Activation::Tanh);
}

fn grad_check_with(sizes: &[usize], batch: usize, seed: u64, act: Activation) {
    let (net, x, c) = grad_case(sizes, batch, seed, act);
    check_param_grads(&net, &x, &c);
    check_input_grads(&net, &x, &c);
}

#[test]
fn backward_matches_finite_differences_3_8_8_2() {
    for (i, batch) in [1usize, 2, 5, 17, 64].into_iter().enumerate() {
        grad_check(&[3, 8, 8, 2], batch, 100 + i as u64);
    }
}

#[test]
fn backward_matches_finite_differences_other_shapes() {
    grad_check(&[3, 2], 9, 1); // a single linear layer
    grad_check(&[6, 3, 5, 1], 11, 2); // bottleneck (wide weight matrix)
    grad_check(&[2, 16, 16, 16, 3], 8, 3); // deeper
    grad_check(&[3, 64, 64, 1], 20, 4); // the real shape, past matrixmultiply's 16-wide tiles
}

/// ReLU nets: parameter and input gradients, with inputs kept at least [`KINK_MARGIN`]
/// away from every kink so that the finite differences see a smooth function.
#[test]
fn relu_backward_matches_finite_differences() {
    let relu = Activation::Relu;
    for (i, batch) in [1usize, 5, 17].into_iter().enumerate() {
        grad_check_with(&[3, 8, 8, 2], batch, 200 + i as u64, relu);
    }
    grad_check_with(&[3, 2], 9, 210, relu); // a single linear layer: no ReLU at all
    grad_check_with(&[6, 3, 5, 1], 11, 211, relu); // bottleneck (wide weight matrix)
    grad_check_with(&[2, 16, 16, 16, 3], 8, 212, relu); // deeper
    grad_check_with(&[5, 64, 64, 1], 20, 213, relu); // a Q-net: (obs, action) → value
}

/// dLoss/dInput on its own, for both activations, on nets with at least two hidden
/// layers and random biases: SAC's actor loss differentiates Q(s, π(s)) through the
/// Q-net's action input, and LAC's Lyapunov condition its critic through the state.
#[test]
fn input_gradient_matches_finite_differences() {
    for act in [Activation::Tanh, Activation::Relu] {
        for (k, (sizes, batch)) in [
            (&[4usize, 16, 16, 2][..], 7usize),
            (&[5, 64, 64, 1], 32),
            (&[3, 8, 8, 8, 1], 13),
        ]
        .into_iter()
        .enumerate()
        {
            let (net, x, c) = grad_case(sizes, batch, 300 + k as u64, act);
            check_input_grads(&net, &x, &c);
        }
    }
}

/// At the kink the subgradient 0 is used: a unit whose output is 0 passes no gradient,
/// whether its pre-activation was negative or exactly 0.
#[test]
fn relu_backward_uses_zero_at_the_kink() {
    let mut net = Mlp::from_flat_with(&[1, 1, 1], &[1.0, 0.0, 1.0, 0.0], Activation::Relu).unwrap();
    for (x, want) in [(-1.0f32, 0.0f32), (0.0, 0.0), (2.0, 1.0)] {
        let (out, tape) = net.forward_train(&Mat::from_element(1, 1, x));
        assert_eq!(out[(0, 0)], x.max(0.0));
        let mut g = net.zero_grads();
        let dx = net.backward(&tape, &Mat::from_element(1, 1, 1.0), &mut g);
        assert_eq!(dx[(0, 0)], want, "dx at x = {x}");
        assert_eq!(g.weights[0][(0, 0)], want * x, "dW_0 at x = {x}");
    }
    // A negative bias turns the unit off for small inputs.
    net.biases[0][0] = -0.5;
    let (_, tape) = net.forward_train(&Mat::from_element(1, 1, 0.25));
    assert_eq!(tape.activations[1][(0, 0)], 0.0);
}

/// The same check against the real (f32, approximate-tanh) forward: coarser, but it ties
/// `backward` to the function that is actually evaluated.
#[test]
fn backward_matches_f32_finite_differences_of_forward() {
    let mut rng = StdRng::seed_from_u64(7);
    let net = random_net(&[3, 8, 8, 2], &mut rng);
    let x = random_mat(3, 6, 1.0, &mut rng);
    let c = random_mat(2, 6, 1.0, &mut rng);
    let loss = |net: &Mlp, x: &Mat| net.forward(x).component_mul(&c).sum() as f64;
    let (_, tape) = net.forward_train(&x);
    let mut grads = net.zero_grads();
    let dx = net.backward(&tape, &c, &mut grads);
    let h = 1e-2f32;
    let analytic = grads.slices().concat();
    let flat = net.to_flat();
    let sizes = net.sizes();
    let mut num = Vec::new();
    for k in 0..flat.len() {
        let mut p = flat.clone();
        p[k] += h;
        let lp = loss(&Mlp::from_flat(&sizes, &p).unwrap(), &x);
        p[k] -= 2.0 * h;
        let lm = loss(&Mlp::from_flat(&sizes, &p).unwrap(), &x);
        num.push((lp - lm) / (2.0 * h as f64));
    }
    let err: f64 = analytic
        .iter()
        .zip(&num)
        .map(|(&a, &n)| (a as f64 - n).powi(2))
        .sum::<f64>();
    let norm: f64 = num.iter().map(|n| n * n).sum::<f64>();
    assert!(
        err.sqrt() <= 1e-2 * norm.sqrt(),
        "relative error {}",
        (err / norm).sqrt()
    );
    for k in 0..x.len() {
        let mut xp = x.clone();
        xp.as_mut_slice()[k] += h;
        let lp = loss(&net, &xp);
        xp.as_mut_slice()[k] -= 2.0 * h;
        let lm = loss(&net, &xp);
        let n = (lp - lm) / (2.0 * h as f64);
        let a = dx.as_slice()[k] as f64;
        assert!(
            (a - n).abs() <= 1e-2 * n.abs() + 1e-3,
            "dx[{k}]: {a} vs {n}"
        );
    }
}

#[test]
fn forward_matches_exact_f64_reference() {
    let mut rng = StdRng::seed_from_u64(11);
    let net = random_net(&[3, 64, 64, 1], &mut rng);
    let x = random_mat(3, 300, 3.0, &mut rng);
    let flat: Vec<f64> = net.to_flat().iter().map(|&v| v as f64).collect();
    let want = forward64(&net.sizes(), &flat, &to64(&x));
    let got = net.forward(&x);
    let err = (to64(&got) - &want).abs().max();
    assert!(err < 1e-4, "max abs error {err}");
    let exact = net.forward_f64(&to64(&x));
    assert!((exact - &want).abs().max() < 1e-12);
}

#[test]
fn relu_forward_matches_exact_f64_reference() {
    let mut rng = StdRng::seed_from_u64(14);
    let net = random_net_with(&[3, 64, 64, 1], Activation::Relu, &mut rng);
    let x = random_mat(3, 300, 3.0, &mut rng);
    let flat: Vec<f64> = net.to_flat().iter().map(|&v| v as f64).collect();
    let want = forward64_with(&net.sizes(), &flat, &to64(&x), Activation::Relu);
    let got = net.forward(&x);
    let err = (to64(&got) - &want).abs().max();
    assert!(err < 1e-4, "max abs error {err}");
    let exact = net.forward_f64(&to64(&x));
    assert!((exact - &want).abs().max() < 1e-12);
    // The hidden activations on the tape are exactly max(0, pre-activation) of the f32
    // products, and a fair share of units is off.
    let (_, tape) = net.forward_train(&x);
    let hidden = &tape.activations[1];
    assert!(hidden.iter().all(|&a| a >= 0.0));
    let off = hidden.iter().filter(|&&a| a == 0.0).count() as f64 / hidden.len() as f64;
    assert!((0.2..0.8).contains(&off), "{off} of the units are off");
    // The same parameters with tanh give a different function.
    let mut tanh_net = net.clone();
    tanh_net.activation = Activation::Tanh;
    assert_ne!(tanh_net.forward(&x), got);
}

#[test]
fn activation_constructors() {
    assert_eq!(Activation::default(), Activation::Tanh);
    let sizes = [3, 16, 8, 2];
    let tanh = Mlp::new(&sizes, 0.5, &mut StdRng::seed_from_u64(70));
    assert_eq!(tanh.activation, Activation::Tanh);
    let tanh_with = Mlp::new_with(
        &sizes,
        0.5,
        Activation::Tanh,
        &mut StdRng::seed_from_u64(70),
    );
    assert_eq!(tanh_with, tanh);
    // ReLU nets get the same init (same random draws), only the activation differs.
    let relu = Mlp::new_with(
        &sizes,
        0.5,
        Activation::Relu,
        &mut StdRng::seed_from_u64(70),
    );
    assert_eq!(relu.activation, Activation::Relu);
    assert_eq!(relu.to_flat(), tanh.to_flat());
    assert_ne!(relu, tanh);
    // The flat layout does not carry the activation; from_flat means tanh.
    let flat = relu.to_flat();
    assert_eq!(Mlp::from_flat(&sizes, &flat).unwrap(), tanh);
    assert_eq!(
        Mlp::from_flat_with(&sizes, &flat, Activation::Relu).unwrap(),
        relu
    );
    assert!(Mlp::from_flat_with(&sizes, &flat[1..], Activation::Relu).is_err());
}

#[test]
fn backward_adds_into_grads() {
    let mut rng = StdRng::seed_from_u64(12);
    let net = random_net(&[3, 8, 2], &mut rng);
    let x = random_mat(3, 10, 1.0, &mut rng);
    let c = random_mat(2, 10, 1.0, &mut rng);
    let (_, tape) = net.forward_train(&x);
    let mut once = net.zero_grads();
    let dx1 = net.backward(&tape, &c, &mut once);
    let mut twice = net.zero_grads();
    net.backward(&tape, &c, &mut twice);
    let dx2 = net.backward(&tape, &c, &mut twice);
    assert_eq!(dx1, dx2);
    let mut doubled = once.clone();
    doubled.scale(2.0);
    for (a, b) in twice.slices().iter().zip(doubled.slices()) {
        for (x, y) in a.iter().zip(b) {
            assert!((x - y).abs() <= 1e-6 * y.abs().max(1.0));
        }
    }
    let mut sum = once.clone();
    sum.add_assign(&once);
    assert_eq!(sum, doubled);
    twice.fill_zero();
    assert_eq!(twice, net.zero_grads());
}

#[test]
fn empty_batch_is_fine() {
    let mut rng = StdRng::seed_from_u64(13);
    let net = random_net(&[3, 8, 2], &mut rng);
    let x = Mat::zeros(3, 0);
    let (out, tape) = net.forward_train(&x);
    assert_eq!(out.shape(), (2, 0));
    let mut g = net.zero_grads();
    let dx = net.backward(&tape, &Mat::zeros(2, 0), &mut g);
    assert_eq!(dx.shape(), (3, 0));
    assert_eq!(g, net.zero_grads());
}

#[test]
#[should_panic(expected = "input has 4 rows")]
fn forward_rejects_wrong_input_dim() {
    let net = Mlp::new(&[3, 4, 1], 1.0, &mut StdRng::seed_from_u64(0));
    net.forward(&Mat::zeros(4, 2));
}

#[test]
fn flat_round_trip_and_layout() {
    let mut rng = StdRng::seed_from_u64(20);
    let net = random_net(&[3, 5, 4, 2], &mut rng);
    assert_eq!(net.sizes(), vec![3, 5, 4, 2]);
    assert_eq!(
        (net.input_dim(), net.output_dim(), net.n_layers()),
        (3, 2, 3)
    );
    let n = 3 * 5 + 5 + 5 * 4 + 4 + 4 * 2 + 2;
    assert_eq!(net.n_params(), n);
    assert_eq!(Mlp::n_params_for(&[3, 5, 4, 2]), n);
    let flat = net.to_flat();
    assert_eq!(flat.len(), n);
    // Layout: W_0 column-major, then b_0, then W_1 …
    assert_eq!(flat[0], net.weights[0][(0, 0)]);
    assert_eq!(flat[1], net.weights[0][(1, 0)]);
    assert_eq!(flat[5], net.weights[0][(0, 1)]);
    assert_eq!(flat[15], net.biases[0][0]);
    assert_eq!(flat[20], net.weights[1][(0, 0)]);
    let back = Mlp::from_flat(&net.sizes(), &flat).unwrap();
    assert_eq!(back, net);
    // param_slices(_mut) and grads' slices follow the same order.
    assert_eq!(net.param_slices().concat(), flat);
    let mut copy = net.clone();
    for (k, s) in copy.param_slices_mut().into_iter().enumerate() {
        s.fill(k as f32);
    }
    let mut grads = net.zero_grads();
    for (k, s) in grads.slices_mut().into_iter().enumerate() {
        s.fill(k as f32);
    }
    assert_eq!(copy.to_flat(), grads.slices().concat());
    assert_eq!(grads.to_flat(), copy.to_flat());
    assert_eq!(copy.biases[1][0], 3.0);
}

#[test]
fn from_flat_rejects_bad_shapes() {
    let sizes = [3, 4, 1];
    let n = Mlp::n_params_for(&sizes);
    assert!(Mlp::from_flat(&sizes, &vec![0.0; n]).is_ok());
    for len in [0, n - 1, n + 1] {
        let e = Mlp::from_flat(&sizes, &vec![0.0; len]).unwrap_err();
        assert!(e.to_string().contains("need"), "{e}");
    }
    assert!(Mlp::from_flat(&[3], &[]).is_err());
    assert!(Mlp::from_flat(&[], &[]).is_err());
    assert!(Mlp::from_flat(&[3, 0, 1], &[0.0; 1]).is_err());
    assert!(Mlp::from_flat(&[0, 2], &[0.0; 2]).is_err());
}

/// `‖WᵀW − g²I‖` (tall) or `‖WWᵀ − g²I‖` (wide).
fn orthogonality_error(w: &Mat, gain: f32) -> f32 {
    let g2 = gain * gain;
    let gram = if w.nrows() >= w.ncols() {
        w.transpose() * w
    } else {
        w * w.transpose()
    };
    let id = Mat::identity(gram.nrows(), gram.ncols()) * g2;
    (gram - id).abs().max()
}

#[test]
fn orthogonal_init() {
    let mut rng = StdRng::seed_from_u64(30);
    let net = Mlp::new(&[3, 64, 64, 1], 0.01, &mut rng);
    let s2 = std::f32::consts::SQRT_2;
    assert!(orthogonality_error(&net.weights[0], s2) < 1e-5); // 64×3: orthonormal columns
    assert!(orthogonality_error(&net.weights[1], s2) < 1e-5); // 64×64: orthogonal
    assert!(orthogonality_error(&(net.weights[1].transpose()), s2) < 1e-5);
    assert!(orthogonality_error(&net.weights[2], 0.01) < 1e-7); // 1×64: a row of norm 0.01
    assert!(net.biases.iter().all(|b| b.iter().all(|&v| v == 0.0)));

    // A wide hidden layer gets orthonormal rows.
    let net = Mlp::new(&[64, 8, 2], 1.0, &mut rng);
    assert!(orthogonality_error(&net.weights[0], s2) < 1e-5);
    assert!(orthogonality_error(&net.weights[1], 1.0) < 1e-5);

    // Deterministic in the seed, different across seeds, and not sign-biased.
    let a = Mlp::new(&[3, 16, 1], 1.0, &mut StdRng::seed_from_u64(5));
    let b = Mlp::new(&[3, 16, 1], 1.0, &mut StdRng::seed_from_u64(5));
    let c = Mlp::new(&[3, 16, 1], 1.0, &mut StdRng::seed_from_u64(6));
    assert_eq!(a, b);
    assert_ne!(a, c);
    let mut positive_diag = 0;
    let trials = 400;
    for seed in 0..trials {
        let n = Mlp::new(&[4, 4, 1], 1.0, &mut StdRng::seed_from_u64(seed));
        positive_diag += (n.weights[0][(0, 0)] > 0.0) as u32;
    }
    assert!(
        (120..280).contains(&positive_diag),
        "{positive_diag} of {trials}"
    );
}

#[test]
#[should_panic(expected = "zero")]
fn new_rejects_zero_sizes() {
    Mlp::new(&[3, 0, 1], 1.0, &mut StdRng::seed_from_u64(0));
}

#[test]
fn lipschitz_bound_is_tight_for_a_linear_layer() {
    let mut rng = StdRng::seed_from_u64(40);
    let net = random_net(&[5, 3], &mut rng);
    let l = net.lipschitz_bound();
    let svd = to64(&net.weights[0]).svd(false, true);
    let (k, &smax) = svd
        .singular_values
        .iter()
        .enumerate()
        .max_by(|a, b| a.1.total_cmp(b.1))
        .unwrap();
    let v = svd.v_t.unwrap().row(k).transpose().map(|x| x as f32);
    let zero = Mat::zeros(5, 1);
    let dir = Mat::from_column_slice(5, 1, v.as_slice());
    let ratio = (net.forward(&dir) - net.forward(&zero)).norm() / dir.norm();
    assert!((l as f64) >= smax);
    assert!((ratio - l).abs() < 1e-4 * l, "ratio {ratio} vs bound {l}");
}

fn scaled_net(sizes: &[usize], scale: f32, seed: u64, act: Activation) -> Mlp {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut net = random_net_with(sizes, act, &mut rng);
    for w in &mut net.weights {
        *w *= scale;
    }
    net
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(64))]

    #[test]
    fn lipschitz_bound_bounds_difference_quotients(
        seed in any::<u64>(),
        scale in 0.3f32..3.0,
        deep in any::<bool>(),
        relu in any::<bool>(),
        x in prop::collection::vec(-3.0f32..3.0, 3),
        dir in prop::collection::vec(-1.0f32..1.0, 3),
        step in 1e-3f32..3.0,
    ) {
        let sizes: &[usize] = if deep { &[3, 16, 16, 16, 2] } else { &[3, 8, 8, 2] };
        let act = if relu { Activation::Relu } else { Activation::Tanh };
        let net = scaled_net(sizes, scale, seed, act);
        let l = net.lipschitz_bound();
        prop_assert!(l.is_finite() && l > 0.0);
        let xa = Mat::from_column_slice(3, 1, &x);
        let d = Mat::from_column_slice(3, 1, &dir);
        prop_assume!(d.norm() > 1e-3);
        let xb = &xa + &d * (step / d.norm());
        let dist = (&xb - &xa).norm();
        let df = (net.forward(&xb) - net.forward(&xa)).norm();
        prop_assert!(df <= l * dist * (1.0 + 1e-4) + 1e-5, "|Δf| {} > L {} · |Δx| {}", df, l, dist);
    }
}

/// `forward` works through the batch in column blocks with scratch buffers; it must give
/// exactly what the whole-batch `forward_train` gives, for ragged blocks and for hidden
/// layers of different widths.
#[test]
fn blocked_forward_equals_forward_train() {
    let mut rng = StdRng::seed_from_u64(50);
    let shapes = [
        &[3usize, 64, 64, 1][..],
        &[3, 64, 16, 32, 2],
        &[5, 3],
        &[4, 7, 1],
    ];
    let relu = Activation::Relu;
    let cases = shapes.iter().map(|&s| (s, Activation::Tanh));
    for (sizes, act) in cases.chain(shapes.iter().map(|&s| (s, relu))) {
        let net = random_net_with(sizes, act, &mut rng);
        for batch in [1usize, 255, 256, 257, 1000] {
            let x = random_mat(sizes[0], batch, 2.0, &mut rng);
            let (out, tape) = net.forward_train(&x);
            assert_eq!(net.forward(&x), out, "{act:?} {sizes:?} batch {batch}");
            assert_eq!(tape.activations.len(), sizes.len());
            assert_eq!(tape.activations[0], x);
            assert_eq!(tape.activations.last().unwrap(), &out);
            // Each sample is processed independently of the others.
            let j = batch / 2;
            let single = net.forward(&x.columns(j, 1).into_owned());
            assert_eq!(single.column(0), out.column(j), "{sizes:?} batch {batch}");
        }
    }
}

#[test]
fn forward_train_into_reuses_a_tape_across_batch_sizes() {
    let mut rng = StdRng::seed_from_u64(60);
    let net = random_net(&[3, 16, 8, 2], &mut rng);
    let other = random_net(&[5, 4, 1], &mut rng);
    let mut tape = polyc_nn::Tape::default();
    for batch in [7usize, 300, 7, 0, 1] {
        let x = random_mat(3, batch, 1.0, &mut rng);
        let (want_out, want_tape) = net.forward_train(&x);
        let out = net.forward_train_into(&x, &mut tape).clone();
        assert_eq!(out, want_out);
        assert_eq!(tape.activations, want_tape.activations);
        // Gradients from the reused tape match.
        let c = random_mat(2, batch, 1.0, &mut rng);
        let (mut g1, mut g2) = (net.zero_grads(), net.zero_grads());
        assert_eq!(
            net.backward(&tape, &c, &mut g1),
            net.backward(&want_tape, &c, &mut g2)
        );
        assert_eq!(g1, g2);
    }
    // A tape from a differently shaped net is simply reshaped.
    let x = random_mat(5, 9, 1.0, &mut rng);
    assert_eq!(other.forward_train_into(&x, &mut tape), &other.forward(&x));
    assert_eq!(tape.activations.len(), 3);
}

#[test]
fn polyak_toward_follows_the_formula() {
    let mut rng = StdRng::seed_from_u64(80);
    let sizes = [5, 16, 16, 1];
    let online = random_net_with(&sizes, Activation::Relu, &mut rng);
    let target0 = random_net_with(&sizes, Activation::Relu, &mut rng);

    let mut copy = target0.clone();
    copy.polyak_toward(&online, 1.0);
    assert_eq!(copy, online, "tau = 1 copies");

    let mut kept = target0.clone();
    kept.polyak_toward(&online, 0.0);
    assert_eq!(kept, target0, "tau = 0 keeps");

    let tau = 0.005f32;
    let mut soft = target0.clone();
    soft.polyak_toward(&online, tau);
    let (t0, on, got) = (target0.to_flat(), online.to_flat(), soft.to_flat());
    let t = tau as f64;
    for k in 0..t0.len() {
        let want = (1.0 - t) * t0[k] as f64 + t * on[k] as f64;
        let tol = 1e-6 * (t0[k].abs() + on[k].abs()) as f64 + 1e-9;
        assert!(
            (got[k] as f64 - want).abs() <= tol,
            "param {k}: {} vs {want}",
            got[k]
        );
    }
    // Repeated updates converge to the online net geometrically: after n steps the
    // remaining gap is (1 − τ)ⁿ of the first.
    let mut target = target0.clone();
    for _ in 0..1000 {
        target.polyak_toward(&online, tau);
    }
    let gap = |m: &Mlp| -> f64 {
        let flat = m.to_flat();
        flat.iter()
            .zip(&on)
            .map(|(&a, &b)| ((a - b) as f64).powi(2))
            .sum::<f64>()
            .sqrt()
    };
    let ratio = gap(&target) / gap(&target0);
    let want = (1.0 - t).powi(1000);
    assert!((ratio - want).abs() < 1e-3 * want, "{ratio} vs {want}");
}

#[test]
#[should_panic(expected = "shapes differ")]
fn polyak_toward_rejects_other_shapes() {
    let mut rng = StdRng::seed_from_u64(81);
    let mut a = Mlp::new(&[3, 8, 1], 1.0, &mut rng);
    let b = Mlp::new(&[3, 9, 1], 1.0, &mut rng);
    a.polyak_toward(&b, 0.5);
}

#[test]
#[should_panic(expected = "activations differ")]
fn polyak_toward_rejects_another_activation() {
    let mut rng = StdRng::seed_from_u64(82);
    let mut a = Mlp::new(&[3, 8, 1], 1.0, &mut rng);
    let b = Mlp::new_with(&[3, 8, 1], 1.0, Activation::Relu, &mut rng);
    a.polyak_toward(&b, 0.5);
}
