//! The floor under `envs bench` for a MuJoCo env: the same model stepped with nothing but MuJoCo's own calls
//! (random controls, `frame_skip` x `mj_step`), no observation, reward or contact-force pass. Episodes end
//! after 1000 steps, or for the humanoid models like Humanoid's (torso height outside (1, 2)), and restart
//! with Gymnasium's reset (`mj_resetData`, U(±0.01) noise, `mj_forward`), so both visit the same kind of
//! states.
//!
//! Controls are uniform over the actuator ranges, or with `gaussian:STD` drawn as an untrained Gaussian
//! policy acts (N(0, STD) clipped to [-1, 1], then mapped onto the ranges, as `ppo` does; `gaussian` alone
//! is STD 1, `ppo`'s initial std, a third of them at a bound). States differ with the controls, and so does
//! the cost of a step (BENCHMARKS.md, "PPO training speed").
//!
//! `cargo run --release -p envs --example mujoco_raw -- humanoid.xml 5 100000 [COPIES] [uniform|gaussian[:STD]]`

use anyhow::{Context, Result};
use envs::mujoco::Simulation;
use rand::{Rng, SeedableRng};
use std::time::Instant;

fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let xml = args.first().map(String::as_str).unwrap_or("humanoid.xml");
    let frame_skip: usize = args.get(1).map(|s| s.parse()).transpose()?.unwrap_or(5);
    let steps: usize = args.get(2).map(|s| s.parse()).transpose()?.unwrap_or(100_000);
    // Several simulations stepped in turn, as a vector env's copies are (their data competes for cache).
    let copies: usize = args.get(3).map(|s| s.parse()).transpose()?.unwrap_or(1);
    let gaussian: Option<f64> = match args.get(4).map(String::as_str) {
        None | Some("uniform") => None,
        Some(g) if g.starts_with("gaussian") => {
            Some(g.strip_prefix("gaussian:").map_or(Ok(1.0), str::parse)?)
        }
        Some(other) => anyhow::bail!("controls are `uniform` or `gaussian[:STD]`, got `{other}`"),
    };
    let mut sims = (0..copies.max(1))
        .map(|i| {
            let mut sim = Simulation::load(xml, frame_skip).context("loading the model")?;
            sim.rng = rand_chacha::ChaCha8Rng::seed_from_u64(i as u64);
            Ok(sim)
        })
        .collect::<Result<Vec<_>>>()?;
    let ranges = sims[0].model.actuator_ctrlrange().to_vec();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let controls: Vec<f64> = (0..1024 * ranges.len())
        .map(|i| {
            let [low, high] = ranges[i % ranges.len()];
            if let Some(std) = gaussian {
                let unit =
                    (std * rng.sample::<f64, _>(rand_distr::StandardNormal)).clamp(-1.0, 1.0);
                low + (unit + 1.0) * 0.5 * (high - low)
            } else {
                rng.random_range(low..high)
            }
        })
        .collect();
    let reset = |sim: &mut Simulation| sim.reset_with_uniform_noise(0.01);
    sims.iter_mut().for_each(reset);
    let falls = xml.starts_with("humanoid");
    let mut episode_steps = vec![0; sims.len()];
    let mut episodes = 0;
    let start = Instant::now();
    for step in 0..steps {
        let (i, batch) = (step % sims.len(), step % 1024);
        let sim = &mut sims[i];
        sim.data
            .ctrl_mut()
            .copy_from_slice(&controls[batch * ranges.len()..(batch + 1) * ranges.len()]);
        for _ in 0..frame_skip {
            sim.data.step();
        }
        episode_steps[i] += 1;
        let z = sim.data.qpos()[2];
        if (falls && !(1.0 < z && z < 2.0)) || episode_steps[i] == 1000 {
            reset(sim);
            (episode_steps[i], episodes) = (0, episodes + 1);
        }
    }
    let seconds = start.elapsed().as_secs_f64();
    println!(
        "{}",
        serde_json::json!({"model": xml, "controls_std": gaussian, "frame_skip": frame_skip, "copies": sims.len(), "env_steps": steps,
                           "episodes": episodes, "seconds": seconds, "steps_per_second": steps as f64 / seconds})
    );
    Ok(())
}
