//! PPO's Atari update on the Nature CNN, timed without an env: the rlx-rs side of
//! `scripts/bench_torch_cnn.py` (same shapes, same steps). A policy and a critic torso (4 actions), each
//! with Adam behind global-norm clipping, on minibatches of 256 random 4x84x84 frames (bytes, as ppo's
//! rollout buffer keeps them): one minibatch step is a policy loss through the categorical head and a value
//! loss, each minimised, side by side as in ppo. Acting is one sampled action and one value for 8 frames
//! (`f32` values, as the env hands them on). Prints JSON: seconds per minibatch step and per acting pass, the
//! arithmetic of each (GFLOP, counted from the layers' shapes) and what gemm multiplies per second on this
//! machine's `THREADS` cores at once, measured right after: a step can take no less than its GFLOP at that
//! rate (the "gemm floor"; its kernels run near the cores' FP32 peak, BENCHMARKS.md "Atari PPO training
//! speed").
//!
//! `cargo run --release -p envs --example cnn_update [THREADS] [MINIBATCH_STEPS] [ACTING_PASSES]`

use candle_core::Tensor;
use envs::nn::cnn::NATURE_CNN_CONVS;
use envs::nn::{batch, pixel_batch, side_by_side, ActorCritic};
use envs::ObservationIndices;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

// As in the algorithm binaries.
#[global_allocator]
static GLOBAL: mimalloc::MiMalloc = mimalloc::MiMalloc;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let threads: u64 = args.next().map(|a| a.parse()).transpose()?.unwrap_or(2);
    let steps: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(16);
    let acting_passes: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(1024);
    anyhow::ensure!(threads >= 1, "THREADS is the update's thread count, at least 1 (got 0)");
    envs::run::set_threads(Some(threads));
    let (image, actions, minibatch) = ([4, 84, 84], 4, 256);
    let obs_dim = image.iter().product::<usize>();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let indices = ObservationIndices::default();
    let mut agent = ActorCritic::new(
        (obs_dim, Some(image), &indices),
        (actions, true),
        (64, 1.0),
        (2.5e-4, 0.5),
        &mut rng,
    )?;
    // Frames as the rollout buffer keeps them, one byte per pixel.
    let frames: Vec<u8> = (0..minibatch * obs_dim).map(|_| rng.random_range(0..=255)).collect();
    let taken: Vec<f32> = (0..minibatch)
        .flat_map(|i| (0..actions).map(move |a| f32::from(u8::from(a == i % actions))))
        .collect();
    let advantages: Vec<f32> = (0..minibatch).map(|_| rng.random_range(-1.0..1.0)).collect();

    // As ppo's update: the policy's and the critic's steps side by side on the update's two threads.
    let minibatch_step = |agent: &mut ActorCritic| -> anyhow::Result<()> {
        let obs = pixel_batch(&frames, obs_dim)?;
        let (policy, policy_optimizer) = (&agent.policy, &mut agent.policy_optimizer);
        let (critic, critic_optimizer) = (&agent.critic, &mut agent.critic_optimizer);
        let (policy_step, critic_step) = side_by_side(
            || -> anyhow::Result<()> {
                let evaluation = policy.evaluate(&obs, &batch(&taken, actions)?)?;
                let advantages = Tensor::from_slice(&advantages, minibatch, obs.device())?;
                let policy_loss = ((evaluation.log_prob * advantages)?.mean_all()?.neg()?
                    - (evaluation.entropy.mean_all()? * 0.01)?)?;
                policy_optimizer.minimize(&policy_loss)?;
                Ok(())
            },
            || -> anyhow::Result<()> {
                let value_loss = (critic.forward(&obs)?.sqr()?.mean_all()? * 0.5)?;
                critic_optimizer.minimize(&value_loss)?;
                Ok(())
            },
        );
        policy_step?;
        critic_step
    };
    // Acting reads the env's observations, f32 values.
    let acting_frames: Vec<f32> = frames[..8 * obs_dim].iter().map(|&p| f32::from(p)).collect();
    for _ in 0..2 {
        minibatch_step(&mut agent)?;
        agent.act(&acting_frames, &mut rng)?;
    }
    let started = Instant::now();
    for _ in 0..steps {
        minibatch_step(&mut agent)?;
    }
    let step_seconds = started.elapsed().as_secs_f64() / steps as f64;
    let started = Instant::now();
    for _ in 0..acting_passes {
        agent.act(&acting_frames, &mut rng)?;
    }
    let acting_seconds = started.elapsed().as_secs_f64() / acting_passes as f64;
    let (forward, backward) = nature_cnn_flop_per_image(image, actions);
    let step_gflop = 2.0 * minibatch as f64 * (forward + backward) / 1e9;
    let acting_gflop = 2.0 * 8.0 * forward / 1e9;
    let gemm_gflops = gemm_rate(threads as usize)?;
    println!(
        "{{\"threads\": {threads}, \"minibatch_step_seconds\": {step_seconds:.4}, \"acting_pass_seconds\": {acting_seconds:.5}, \"minibatch_step_gflop\": {step_gflop:.3}, \"acting_pass_gflop\": {acting_gflop:.4}, \"gemm_gflops\": {gemm_gflops:.1}}}"
    );
    Ok(())
}

/// Floating-point operations (2 per multiply-add) of one torso for one frame: its forward pass, and its
/// backward pass (every weight gradient, and the input gradient of every layer but the first, whose input
/// is the frames).
fn nature_cnn_flop_per_image([channels, height, width]: [usize; 3], outputs: usize) -> (f64, f64) {
    let (mut channels, mut height, mut width) = (channels, height, width);
    let (mut forward, mut input_gradients) = (0.0, 0.0);
    for (index, (filters, kernel, stride)) in NATURE_CNN_CONVS.into_iter().enumerate() {
        (height, width) = ((height - kernel) / stride + 1, (width - kernel) / stride + 1);
        let flop = 2.0 * (height * width * channels * kernel * kernel * filters) as f64;
        forward += flop;
        if index > 0 {
            input_gradients += flop;
        }
        channels = filters;
    }
    let dense = 2.0 * (channels * height * width * 512 + 512 * outputs) as f64;
    (forward + dense, forward + dense + input_gradients + dense)
}

/// GFLOP/s of `threads` threads at once, each multiplying 512 x 512 matrices on its own (candle's matmul,
/// gemm's kernels on one thread each after `set_threads`; the shape runs them at full speed): what the
/// step's arithmetic can go at on these cores.
fn gemm_rate(threads: usize) -> anyhow::Result<f64> {
    const N: usize = 512;
    const PRODUCTS: usize = 40;
    let a = Tensor::full(0.5f32, (N, N), &candle_core::Device::Cpu)?;
    let b = Tensor::full(0.25f32, (N, N), &candle_core::Device::Cpu)?;
    // Every thread multiplies once before the clock starts, and waits for the others even if that failed.
    let ready = std::sync::Barrier::new(threads + 1);
    let (started, results) = std::thread::scope(|scope| {
        let workers: Vec<_> = (0..threads)
            .map(|_| {
                scope.spawn(|| -> candle_core::Result<()> {
                    let warm_up = a.matmul(&b);
                    ready.wait();
                    warm_up?;
                    for _ in 0..PRODUCTS {
                        std::hint::black_box(a.matmul(&b)?);
                    }
                    Ok(())
                })
            })
            .collect();
        ready.wait();
        let started = Instant::now();
        (started, workers.into_iter().map(|worker| worker.join()).collect::<Vec<_>>())
    });
    let elapsed = started.elapsed().as_secs_f64();
    for result in results {
        result.map_err(|_| anyhow::anyhow!("a gemm-rate thread panicked"))??;
    }
    let flop = (threads * PRODUCTS) as f64 * 2.0 * (N * N * N) as f64;
    Ok(flop / elapsed / 1e9)
}
