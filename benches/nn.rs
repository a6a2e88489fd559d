//! The RL network kernels on the study's DQN shape (one-hot 81 → 64 → 64 → 2): one forward pass,
//! one forward + backward pass, a DQN minibatch's batched passes (26 distinct observations), one
//! Adam step. `cargo bench --bench nn`; `STAYGO_PORTABLE=1` times the portable kernels.

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use rand::SeedableRng;
use staygo_agent::decision::rl::nn::{Activation, Backprop, BatchBackprop, BatchTrace, Init, Mlp, Trace};
use staygo_agent::decision::rl::optim::Adam;
use std::hint::black_box;

fn kernels(c: &mut Criterion) {
    let mut rng = rand::rngs::ChaCha8Rng::seed_from_u64(1);
    let net = Mlp::new(81, &[64, 64], 2, Activation::Relu, 0);
    let mut params = vec![0f32; net.len()];
    net.init(&mut params, Init::PyTorchDefault, &mut rng);
    let mut trace = Trace::default();
    let mut grads = vec![0f32; net.len()];
    let mut scratch = Backprop::default();
    let mut group = c.benchmark_group("dqn-net");
    let mut obs = 0;
    group.bench_function("forward", |b| {
        b.iter(|| {
            obs = (obs + 1) % 81;
            net.forward(&params, black_box(obs), &mut trace);
            trace.output()[0]
        })
    });
    group.bench_function("forward+backward", |b| {
        b.iter(|| {
            obs = (obs + 1) % 81;
            net.forward(&params, black_box(obs), &mut trace);
            net.backward(&params, &trace, &[0.1, 0.0], &mut grads, &mut scratch);
        })
    });
    // A DQN minibatch has ≈ 26 distinct observations of 81.
    let batch_obs: Vec<usize> = (0..26).map(|i| (i * 7) % 81).collect();
    let d_outs: Vec<f32> = (0..batch_obs.len() * 2).map(|i| ((i as f32) * 0.7).sin() * 0.01).collect();
    let (mut batch, mut back) = (BatchTrace::default(), BatchBackprop::default());
    group.throughput(Throughput::Elements(batch_obs.len() as u64));
    group.bench_function("batched forward+backward, 26 samples", |b| {
        b.iter(|| {
            net.forward_batch(&params, black_box(&batch_obs), &mut batch);
            net.backward_batch(&params, &batch, &d_outs, &mut grads, &mut back);
        })
    });
    let mut adam = Adam::new(net.len(), 1e-4, 1e-8);
    let gradient = grads.clone();
    group.throughput(Throughput::Elements(net.len() as u64));
    group.bench_function("Adam step", |b| {
        b.iter(|| {
            let mut g = gradient.clone();
            adam.update(&mut params, &mut g, 1.0);
        })
    });
    group.finish();
}

criterion_group!(benches, kernels);
criterion_main!(benches);
