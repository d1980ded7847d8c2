//! Adam and global-norm clipping.

use polyc_nn::{clip_global_norm, global_norm, Adam};

#[test]
fn adam_first_steps_match_hand_computation() {
    let mut p = vec![1.0f32, -1.0, 0.5];
    let g = [0.5f32, -2.0, 0.0];
    let mut adam = Adam::new(3, 0.1);
    assert_eq!((adam.beta1, adam.beta2, adam.eps), (0.9, 0.999, 1e-5));
    assert_eq!(adam.state.step, 0);
    adam.step(&mut [&mut p], &[&g]);
    // Step 1: m̂ = g, v̂ = g², so each parameter moves by lr·g/(|g| + ε).
    let expect = [
        1.0 - 0.1 * 0.5 / (0.5 + 1e-5),
        -1.0 + 0.1 * 2.0 / (2.0 + 1e-5),
        0.5,
    ];
    for (a, b) in p.iter().zip(expect) {
        assert!((a - b).abs() < 1e-7, "{a} vs {b}");
    }
    assert_eq!(adam.state.step, 1);
    for (k, &gk) in g.iter().enumerate() {
        // (1 − β) is formed in f32, so compare relatively.
        assert!((adam.state.m[k] - 0.1 * gk).abs() <= 1e-6 * gk.abs());
        assert!((adam.state.v[k] - 0.001 * gk * gk).abs() <= 1e-4 * 0.001 * gk * gk);
    }
    // Step 2 with a different gradient, computed in f64 from the formulas.
    let g2 = [-1.0f32, 1.0, 3.0];
    let before = p.clone();
    adam.step(&mut [&mut p], &[&g2]);
    for k in 0..3 {
        let (g1, g2) = (g[k] as f64, g2[k] as f64);
        let m = 0.9 * (0.1 * g1) + 0.1 * g2;
        let v = 0.999 * (0.001 * g1 * g1) + 0.001 * g2 * g2;
        let mh = m / (1.0 - 0.9f64.powi(2));
        let vh = v / (1.0 - 0.999f64.powi(2));
        let want = before[k] as f64 - 0.1 * mh / (vh.sqrt() + 1e-5);
        assert!(
            (p[k] as f64 - want).abs() < 1e-6,
            "p[{k}] = {} vs {want}",
            p[k]
        );
    }
}

#[test]
fn adam_minimises_a_quadratic() {
    // f(p) = Σ c_k (p_k − t_k)², badly conditioned on purpose.
    let t = [3.0f32, -2.0, 0.5, 10.0];
    let c = [1.0f32, 100.0, 0.01, 5.0];
    let f = |p: &[f32]| -> f32 {
        p.iter()
            .zip(&t)
            .zip(&c)
            .map(|((p, t), c)| c * (p - t).powi(2))
            .sum()
    };
    let mut p = vec![0.0f32; 4];
    let f0 = f(&p);
    let mut adam = Adam::new(4, 0.05);
    for _ in 0..3000 {
        let g: Vec<f32> = p
            .iter()
            .zip(&t)
            .zip(&c)
            .map(|((p, t), c)| 2.0 * c * (p - t))
            .collect();
        adam.step(&mut [&mut p], &[&g]);
    }
    assert!(f(&p) < 1e-4 * f0, "f = {} (from {f0})", f(&p));
    for (a, b) in p.iter().zip(&t) {
        assert!((a - b).abs() < 0.05, "{a} vs {b}");
    }
}

#[test]
fn adam_over_several_slices_equals_one_concatenated_slice() {
    let mut a1 = vec![1.0f32, 2.0];
    let mut a2 = vec![3.0f32];
    let mut whole = vec![1.0f32, 2.0, 3.0];
    let mut split = Adam::new(3, 0.01);
    let mut joined = Adam::new(3, 0.01);
    for step in 0..5 {
        let g = [0.1 * step as f32, -0.3, 1.0 + step as f32];
        split.step(&mut [&mut a1, &mut a2], &[&g[..2], &g[2..]]);
        joined.step(&mut [&mut whole], &[&g]);
    }
    assert_eq!([a1, a2].concat(), whole);
    assert_eq!(split.state, joined.state);
}

#[test]
#[should_panic(expected = "Adam::step")]
fn adam_panics_on_length_mismatch() {
    let mut p = vec![0.0f32; 3];
    Adam::new(4, 0.1).step(&mut [&mut p], &[&[0.0; 3]]);
}

#[test]
#[should_panic(expected = "Adam::step")]
fn adam_panics_on_slice_mismatch() {
    let mut p = vec![0.0f32; 3];
    Adam::new(3, 0.1).step(&mut [&mut p], &[&[0.0; 2]]);
}

#[test]
fn global_norm_over_slices() {
    assert_eq!(global_norm(&[&[3.0], &[], &[4.0]]), 5.0);
    assert_eq!(global_norm(&[]), 0.0);
}

#[test]
fn clip_scales_down_and_returns_the_norm_before() {
    let mut a = vec![3.0f32, 0.0];
    let mut b = vec![4.0f32];
    let n = clip_global_norm(&mut [&mut a, &mut b], 1.0);
    assert_eq!(n, 5.0);
    let after = global_norm(&[&a, &b]);
    assert!(after <= 1.0 && after > 0.9999, "{after}");
    // Direction kept.
    assert!((a[0] / b[0] - 0.75).abs() < 1e-6);
    assert_eq!(a[1], 0.0);
}

#[test]
fn clip_leaves_small_gradients_alone() {
    let mut a = vec![0.3f32, -0.4];
    let n = clip_global_norm(&mut [&mut a], 1.0);
    assert!((n - 0.5).abs() < 1e-7);
    assert_eq!(a, vec![0.3, -0.4]);
}

#[test]
fn clip_leaves_non_finite_gradients_untouched() {
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut a = vec![100.0f32, bad];
        let mut b = vec![-50.0f32];
        let n = clip_global_norm(&mut [&mut a, &mut b], 1.0);
        assert!(!n.is_finite(), "norm {n} for {bad}");
        assert_eq!(a[0], 100.0);
        assert!(a[1].is_nan() == bad.is_nan() && (bad.is_nan() || a[1] == bad));
        assert_eq!(b, vec![-50.0]);
    }
}
