//! Throughput of the actor's and learner's hot paths on a 3→64→64→1 net.
//!
//! Run with `cargo bench -p polyc-nn --bench forward`; throughput is in samples
//! (matrix columns) per second. The training step is measured both with a fresh tape per
//! step ([`Mlp::forward_train`]) and with one reused tape ([`Mlp::forward_train_into`]).
//! The ReLU group is the same training step on the same shape with ReLU hidden layers
//! (the off-policy algorithms' Q and Lyapunov nets), to compare with tanh.

use criterion::{black_box, criterion_group, criterion_main, BenchmarkId, Criterion, Throughput};
use polyc_nn::{Activation, Mat, Mlp, Tape};
use rand::{rngs::StdRng, Rng, SeedableRng};

const SIZES: [usize; 4] = [3, 64, 64, 1];

fn random_batch(rows: usize, cols: usize, rng: &mut StdRng) -> Mat {
    Mat::from_fn(rows, cols, |_, _| rng.gen_range(-1.0..1.0))
}

fn forward(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(1);
    let net = Mlp::new(&SIZES, 1.0, &mut rng);
    let mut group = c.benchmark_group("forward_3x64x64x1");
    for batch in [64usize, 256, 1024, 4096] {
        let x = random_batch(3, batch, &mut rng);
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_with_input(BenchmarkId::from_parameter(batch), &x, |b, x| {
            b.iter(|| net.forward(black_box(x)))
        });
    }
    group.finish();
}

fn train_step(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(2);
    let net = Mlp::new(&SIZES, 1.0, &mut rng);
    let mut grads = net.zero_grads();
    let mut group = c.benchmark_group("forward_train_backward_3x64x64x1");
    for batch in [256usize, 4096] {
        let x = random_batch(3, batch, &mut rng);
        let g = random_batch(1, batch, &mut rng);
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_with_input(BenchmarkId::new("fresh_tape", batch), &x, |b, x| {
            b.iter(|| {
                let (out, tape) = net.forward_train(black_box(x));
                black_box(out);
                black_box(net.backward(&tape, &g, &mut grads))
            })
        });
        let mut tape = Tape::default();
        group.bench_with_input(BenchmarkId::new("reused_tape", batch), &x, |b, x| {
            b.iter(|| {
                black_box(net.forward_train_into(black_box(x), &mut tape));
                black_box(net.backward(&tape, &g, &mut grads))
            })
        });
    }
    group.finish();
}

fn relu_train_step(c: &mut Criterion) {
    let mut rng = StdRng::seed_from_u64(3);
    let net = Mlp::new_with(&SIZES, 1.0, Activation::Relu, &mut rng);
    let mut grads = net.zero_grads();
    let mut tape = Tape::default();
    let mut group = c.benchmark_group("relu_forward_train_backward_3x64x64x1");
    for batch in [256usize, 4096] {
        let x = random_batch(3, batch, &mut rng);
        let g = random_batch(1, batch, &mut rng);
        group.throughput(Throughput::Elements(batch as u64));
        group.bench_with_input(BenchmarkId::new("reused_tape", batch), &x, |b, x| {
            b.iter(|| {
                black_box(net.forward_train_into(black_box(x), &mut tape));
                black_box(net.backward(&tape, &g, &mut grads))
            })
        });
    }
    group.finish();
}

criterion_group!(benches, forward, train_step, relu_train_step);
criterion_main!(benches);
