//! MLP tests: finite-difference gradient checks, flat layout, init, Lipschitz bound.

use nalgebra::DMatrix;
use polyc_nn::{Mat, Mlp};
use proptest::prelude::*;
use rand::{rngs::StdRng, Rng, SeedableRng};

type M64 = DMatrix<f64>;

fn random_mat(rows: usize, cols: usize, scale: f32, rng: &mut StdRng) -> Mat {
    Mat::from_fn(rows, cols, |_, _| rng.gen_range(-scale..scale))
}

/// A net with non-trivial biases and a well-spread output layer, so every gradient entry
/// is exercised (fresh nets have zero biases and a tiny output gain).
fn random_net(sizes: &[usize], rng: &mut StdRng) -> Mlp {
    let mut net = Mlp::new(sizes, 1.0, rng);
    for b in &mut net.biases {
        for v in b.iter_mut() {
            *v = rng.gen_range(-0.5..0.5);
        }
    }
    net
}

/// Reference forward pass in f64 with the exact tanh, on flat f64 parameters.
fn forward64(sizes: &[usize], flat: &[f64], x: &M64) -> M64 {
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
            z.apply(|v| *v = v.tanh());
        }
        a = z;
    }
    a
}

fn to64(m: &Mat) -> M64 {
    m.map(|v| v as f64)
}

fn loss64(sizes: &[usize], flat: &[f64], x: &M64, c: &M64) -> f64 {
    forward64(sizes, flat, x).component_mul(c).sum()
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

fn grad_check(sizes: &[usize], batch: usize, seed: u64) {
    let mut rng = StdRng::seed_from_u64(seed);
    let net = random_net(sizes, &mut rng);
    let x = random_mat(sizes[0], batch, 1.5, &mut rng);
    let c = random_mat(*sizes.last().unwrap(), batch, 1.0, &mut rng);

    let (out, tape) = net.forward_train(&x);
    assert_eq!(out, net.forward(&x), "forward_train and forward disagree");
    let mut grads = net.zero_grads();
    let dx = net.backward(&tape, &c, &mut grads);
    assert_eq!(dx.shape(), x.shape());

    let flat: Vec<f64> = net.to_flat().iter().map(|&v| v as f64).collect();
    let (x64, c64) = (to64(&x), to64(&c));
    let h = 1e-6;

    // Parameters.
    let mut fd = vec![0.0; flat.len()];
    let mut p = flat.clone();
    for k in 0..flat.len() {
        p[k] = flat[k] + h;
        let lp = loss64(sizes, &p, &x64, &c64);
        p[k] = flat[k] - h;
        let lm = loss64(sizes, &p, &x64, &c64);
        p[k] = flat[k];
        fd[k] = (lp - lm) / (2.0 * h);
    }
    let analytic: Vec<f32> = grads.slices().concat();
    assert_close(&analytic, &fd, &format!("dparams {sizes:?} batch {batch}"));

    // Input.
    let mut fdx = vec![0.0; x64.len()];
    let mut xp = x64.clone();
    for (k, slot) in fdx.iter_mut().enumerate() {
        let x0 = x64.as_slice()[k];
        xp.as_mut_slice()[k] = x0 + h;
        let lp = loss64(sizes, &flat, &xp, &c64);
        xp.as_mut_slice()[k] = x0 - h;
        let lm = loss64(sizes, &flat, &xp, &c64);
        xp.as_mut_slice()[k] = x0;
        *slot = (lp - lm) / (2.0 * h);
    }
    assert_close(
        dx.as_slice(),
        &fdx,
        &format!("dinput {sizes:?} batch {batch}"),
    );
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

fn scaled_net(sizes: &[usize], scale: f32, seed: u64) -> Mlp {
    let mut rng = StdRng::seed_from_u64(seed);
    let mut net = random_net(sizes, &mut rng);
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
        x in prop::collection::vec(-3.0f32..3.0, 3),
        dir in prop::collection::vec(-1.0f32..1.0, 3),
        step in 1e-3f32..3.0,
    ) {
        let sizes: &[usize] = if deep { &[3, 16, 16, 16, 2] } else { &[3, 8, 8, 2] };
        let net = scaled_net(sizes, scale, seed);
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
    for sizes in [
        &[3usize, 64, 64, 1][..],
        &[3, 64, 16, 32, 2],
        &[5, 3],
        &[4, 7, 1],
    ] {
        let net = random_net(sizes, &mut rng);
        for batch in [1usize, 255, 256, 257, 1000] {
            let x = random_mat(sizes[0], batch, 2.0, &mut rng);
            let (out, tape) = net.forward_train(&x);
            assert_eq!(net.forward(&x), out, "{sizes:?} batch {batch}");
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
