//! Where a vector env's MuJoCo steps lose against raw `mj_step`, measured in one process: `COPIES` copies
//! of a MuJoCo env on `THREADS` threads three ways, in alternating bursts of `BURST` vector steps (so a
//! drifting machine moves all three alike), `ROUNDS` times:
//! - **raw**: each thread steps its share of bare simulations of `XML` (controls, `FRAME_SKIP` x `mj_step`,
//!   a Humanoid-style fall check and Gymnasium's reset; no observation, reward or contact forces), as
//!   `mujoco_raw` does;
//! - **apart**: each thread steps its own vector env of its share of the copies (the env's whole step, no
//!   waiting for the other threads);
//! - **together**: one [`VecEnv`] of all copies on `THREADS` threads (every copy finishes a step before the
//!   next begins), as `ppo` steps them.
//!
//! raw -> apart is the env's own work beyond `mj_step`; apart -> together is the vector env's barrier and
//! hand-off. Uniform random controls over the actuator ranges on all three, drawn before timing.
//!
//! `cargo run --release -p envs --example vector_overhead -- Humanoid-v4 humanoid.xml 5 24 2 [ROUNDS] [BURST]`

use anyhow::{Context, Result};
use envs::mujoco::Simulation;
use envs::VecEnv;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

/// Runs `work(thread)` on `threads` scoped threads and returns the env steps per second of `steps` steps.
fn timed(threads: usize, steps: usize, work: impl Fn(usize) -> Result<()> + Sync) -> Result<f64> {
    let started = Instant::now();
    let work = &work;
    std::thread::scope(|scope| {
        let handles: Vec<_> = (0..threads).map(|t| scope.spawn(move || work(t))).collect();
        handles.into_iter().try_for_each(|h| h.join().expect("a stepping thread panicked"))
    })?;
    Ok(steps as f64 / started.elapsed().as_secs_f64())
}

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let arg = |i: usize, default: usize| -> Result<usize> {
        Ok(args.get(i).map(|s| s.parse()).transpose()?.unwrap_or(default))
    };
    let name = args.first().map(String::as_str).unwrap_or("Humanoid-v4");
    let xml = args.get(1).map(String::as_str).unwrap_or("humanoid.xml");
    let (frame_skip, copies, threads) = (arg(2, 5)?, arg(3, 24)?, arg(4, 2)?);
    let (rounds, burst) = (arg(5, 10)?, arg(6, 200)?);
    anyhow::ensure!(
        threads >= 1 && copies.is_multiple_of(threads),
        "COPIES ({copies}) must split evenly over THREADS ({threads})"
    );
    let share = copies / threads;
    let mut together = VecEnv::new(name, copies, 0, threads).context("making the vector env")?;
    let mut apart = (0..threads)
        .map(|t| VecEnv::new(name, share, (t * share) as u64, 1))
        .collect::<Result<Vec<_>>>()?;
    let mut raw = (0..copies)
        .map(|i| {
            let mut sim = Simulation::load(xml, frame_skip).context("loading the model")?;
            sim.rng = ChaCha8Rng::seed_from_u64(i as u64);
            Ok(sim)
        })
        .collect::<Result<Vec<_>>>()?;
    let space = together.spec().action_space.clone();
    let dim = space.flat_dim();
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let mut actions = vec![0.0; 256 * copies * dim];
    for action in actions.chunks_mut(dim) {
        space.sample(&mut rng, action);
    }
    let batch = |i: usize| &actions[(i % 256) * copies * dim..(i % 256 + 1) * copies * dim];
    let reset = |sim: &mut Simulation| sim.reset_with_uniform_noise(0.01);
    raw.iter_mut().for_each(reset);
    let falls = xml.starts_with("humanoid");
    let mut raw_lengths = vec![0usize; copies];
    together.reset()?;
    apart.iter_mut().try_for_each(|env| env.reset().map(|_| ()))?;
    let mut sums = [0.0; 3];
    println!("{name}, {copies} copies on {threads} threads, env steps/s (share of raw)");
    for round in 0..rounds {
        let steps = burst * copies;
        // Each thread owns its share of the raw simulations and of the `apart` envs.
        let raw_shares: Vec<_> = raw.chunks_mut(share).zip(raw_lengths.chunks_mut(share)).collect();
        let raw_shares: Vec<_> = raw_shares.into_iter().map(std::sync::Mutex::new).collect();
        let rate_raw = timed(threads, steps, |t| {
            let (sims, lengths) = &mut *raw_shares[t].lock().expect("one thread per share");
            for i in 0..burst {
                let controls = &batch(round * burst + i)[t * share * dim..(t + 1) * share * dim];
                for ((sim, length), control) in
                    sims.iter_mut().zip(lengths.iter_mut()).zip(controls.chunks(dim))
                {
                    for (ctrl, &a) in sim.data.ctrl_mut().iter_mut().zip(control) {
                        *ctrl = f64::from(a);
                    }
                    for _ in 0..frame_skip {
                        sim.data.step();
                    }
                    *length += 1;
                    let z = sim.data.qpos()[2];
                    if (falls && !(1.0 < z && z < 2.0)) || *length == 1000 {
                        reset(sim);
                        *length = 0;
                    }
                }
            }
            Ok(())
        })?;
        let apart_shares: Vec<_> = apart.iter_mut().map(std::sync::Mutex::new).collect();
        let rate_apart = timed(threads, steps, |t| {
            let env = &mut *apart_shares[t].lock().expect("one thread per share");
            for i in 0..burst {
                env.step(&batch(round * burst + i)[t * share * dim..(t + 1) * share * dim])?;
            }
            Ok(())
        })?;
        let started = Instant::now();
        for i in 0..burst {
            together.step(batch(round * burst + i))?;
        }
        let rate_together = steps as f64 / started.elapsed().as_secs_f64();
        let rates = [rate_raw, rate_apart, rate_together];
        sums.iter_mut().zip(rates).for_each(|(sum, rate)| *sum += rate);
        println!(
            "round {round}: raw {rate_raw:.0}, apart {rate_apart:.0} ({:.1}%), together {rate_together:.0} ({:.1}%)",
            100.0 * rate_apart / rate_raw,
            100.0 * rate_together / rate_raw
        );
    }
    println!(
        "mean: raw {:.0}, apart {:.1}%, together {:.1}% of raw; together {:.1}% of apart",
        sums[0] / rounds as f64,
        100.0 * sums[1] / sums[0],
        100.0 * sums[2] / sums[0],
        100.0 * sums[2] / sums[1]
    );
    Ok(())
}
