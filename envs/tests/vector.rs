//! The vector env: seeding, auto-reset with true final observations, episode statistics, and identical
//! results with and without worker threads.

use envs::{Env, VecEnv};

/// Runs `steps` vector steps with a fixed action pattern and records everything the vector env reports.
fn rollout(name: &str, nr_envs: usize, threads: usize, steps: usize) -> Vec<String> {
    rollout_with_pauses(name, nr_envs, threads, steps, None)
}

/// [`rollout`], sleeping `pause` (if given) before every 50th step, long enough for idle workers to sleep.
fn rollout_with_pauses(
    name: &str,
    nr_envs: usize,
    threads: usize,
    steps: usize,
    pause: Option<std::time::Duration>,
) -> Vec<String> {
    let mut vec_env = VecEnv::new(name, nr_envs, 7, threads).unwrap();
    let action_dim = vec_env.spec().action_space.flat_dim();
    let discrete = vec_env.spec().action_space.kind() == envs::SpaceKind::Discrete;
    let mut log = vec![format!("{:?}", vec_env.reset().unwrap())];
    for t in 0..steps {
        let actions: Vec<f32> =
            (0..nr_envs * action_dim)
                .map(|i| {
                    if discrete {
                        ((t + i) % 2) as f32
                    } else {
                        ((t * 7 + i) % 5) as f32 * 0.5 - 1.0
                    }
                })
                .collect();
        if let Some(pause) = pause.filter(|_| t % 50 == 0) {
            std::thread::sleep(pause);
        }
        let step = vec_env.step(&actions).unwrap();
        log.push(format!(
            "{:?} {:?} {:?} {:?} {:?} {:?}",
            step.observations,
            step.next_observations,
            step.rewards,
            step.terminated,
            step.truncated,
            step.episodes
        ));
    }
    log
}

#[test]
fn worker_threads_do_not_change_results() {
    for name in ["cartpole", "pendulum", "acrobot"] {
        let sequential = rollout(name, 5, 1, 600);
        assert_eq!(sequential, rollout(name, 5, 2, 600), "{name} with 2 threads");
        assert_eq!(sequential, rollout(name, 5, 4, 600), "{name} with 4 threads");
    }
}

#[test]
fn workers_asleep_between_steps_wake_for_the_next_one() {
    // Workers poll for ~1 ms after a step, then sleep until the next one wakes them.
    let pause = Some(std::time::Duration::from_millis(5));
    let sequential = rollout("pendulum", 6, 1, 300);
    assert_eq!(sequential, rollout_with_pauses("pendulum", 6, 2, 300, pause));
    assert_eq!(sequential, rollout_with_pauses("pendulum", 6, 3, 300, pause));
}

/// Cartpole with a fault: every step takes `delay` (a socket env's slow client), and the `panic_at`-th one
/// panics (an env's bug inside a worker thread).
struct Faulty {
    inner: Box<dyn Env>,
    steps: usize,
    panic_at: usize,
    delay: std::time::Duration,
}

impl Faulty {
    fn boxed(panic_at: usize, delay_ms: u64) -> Box<dyn Env> {
        let inner = envs::make("cartpole").unwrap();
        let delay = std::time::Duration::from_millis(delay_ms);
        Box::new(Faulty { inner, steps: 0, panic_at, delay })
    }
}

impl Env for Faulty {
    fn spec(&self) -> &envs::EnvSpec {
        self.inner.spec()
    }
    fn reset(&mut self, seed: Option<u64>, observation: &mut [f32]) -> anyhow::Result<()> {
        self.inner.reset(seed, observation)
    }
    fn step(
        &mut self,
        action: &[f32],
        observation: &mut [f32],
        info: &mut [f64],
    ) -> anyhow::Result<envs::Step> {
        self.steps += 1;
        assert!(self.steps != self.panic_at, "a bug in the env");
        std::thread::sleep(self.delay);
        self.inner.step(action, observation, info)
    }
}

#[test]
fn a_copy_that_panics_on_a_worker_is_an_error_not_a_hang() {
    for threads in [1, 2, 4] {
        let copies =
            (0..8).map(|i| Faulty::boxed(if i == 5 { 3 } else { usize::MAX }, 0)).collect();
        let mut vec_env = VecEnv::from_envs(copies, 0, threads).unwrap();
        vec_env.reset().unwrap();
        for _ in 0..2 {
            vec_env.step(&[0.0; 8]).unwrap();
        }
        let error = format!("{:#}", vec_env.step(&[0.0; 8]).unwrap_err());
        assert!(
            error.contains("env copy 5") && error.contains("a bug in the env"),
            "{threads} threads: {error}"
        );
    }
}

#[test]
fn copy_i_is_seeded_with_seed_plus_i() {
    let mut vec_env = VecEnv::new("pendulum", 3, 40, 1).unwrap();
    let observations = vec_env.reset().unwrap().to_vec();
    for i in 0..3 {
        let mut single = envs::make("pendulum").unwrap();
        let mut first = vec![0.0; 3];
        single.reset(Some(40 + i as u64), &mut first).unwrap();
        assert_eq!(&observations[i * 3..i * 3 + 3], &first[..], "copy {i}");
    }
    assert_ne!(observations[0..3], observations[3..6], "copies must differ");
}

#[test]
fn finished_copies_report_their_next_observation_and_reset() {
    // Pendulum truncates every episode at 200 steps: compare against a single env stepped by hand.
    let mut vec_env = VecEnv::new("pendulum", 2, 3, 1).unwrap();
    vec_env.reset().unwrap();
    let mut reference = envs::make("pendulum").unwrap();
    let mut obs = vec![0.0; 3];
    let mut info = [];
    reference.reset(Some(3), &mut obs).unwrap();
    let mut expected_return = 0.0;
    for t in 1..=200 {
        let step = vec_env.step(&[0.5, -0.5]).unwrap();
        let reference_step = reference.step(&[0.5], &mut obs, &mut info).unwrap();
        expected_return += reference_step.reward;
        assert_eq!(step.next_observations[0..3], obs[..], "step {t}: true next observation");
        assert_eq!(step.rewards[0], reference_step.reward as f32);
        if t < 200 {
            assert!(step.episodes.is_empty() && !step.truncated[0]);
            assert_eq!(step.observations[0..3], obs[..]);
        } else {
            assert!(step.truncated[0] && step.truncated[1] && !step.terminated[0]);
            assert_eq!(step.episodes.len(), 2);
            assert_eq!(step.episodes[0].env_index, 0);
            assert_eq!(step.episodes[0].episode_length, 200);
            assert!((step.episodes[0].episode_return - expected_return).abs() < 1e-9);
            // The copy was reset: the next observation starts a new episode from the continued stream.
            assert_ne!(step.observations[0..3], step.next_observations[0..3]);
            let mut reset_obs = vec![0.0; 3];
            reference.reset(None, &mut reset_obs).unwrap();
            assert_eq!(step.observations[0..3], reset_obs[..]);
        }
    }
    let step = vec_env.step(&[0.5, -0.5]).unwrap();
    assert!(step.episodes.is_empty(), "episode counters restart after the reset");
}

#[test]
fn terminating_episodes_are_counted_with_their_length() {
    // CartPole with a constant push falls within a few dozen steps.
    let mut vec_env = VecEnv::new("CartPole-v1", 1, 0, 1).unwrap();
    vec_env.reset().unwrap();
    let mut steps = 0;
    loop {
        steps += 1;
        let step = vec_env.step(&[1.0]).unwrap();
        if let Some(episode) = step.episodes.first() {
            assert!(step.terminated[0] && !step.truncated[0]);
            assert_eq!(episode.episode_length, steps);
            assert_eq!(episode.episode_return, steps as f64, "reward 1 per step");
            break;
        }
        assert!(steps < 100, "a constant push must topple the pole");
    }
}

#[test]
fn bad_actions_are_errors_that_name_the_problem() {
    let mut vec_env = VecEnv::new("cartpole", 2, 0, 1).unwrap();
    vec_env.reset().unwrap();
    let short = vec_env.step(&[1.0]).unwrap_err().to_string();
    assert!(short.contains("expected 2 actions"), "{short}");
    let invalid = format!("{:#}", vec_env.step(&[1.0, 2.0]).unwrap_err());
    assert!(invalid.contains("env copy 1") && invalid.contains("Discrete(2)"), "{invalid}");
    let mut on_workers = VecEnv::new("cartpole", 4, 0, 2).unwrap();
    on_workers.reset().unwrap();
    let invalid = format!("{:#}", on_workers.step(&[1.0, 0.0, 1.0, 3.0]).unwrap_err());
    assert!(invalid.contains("env copy 3") && invalid.contains("Discrete(2)"), "{invalid}");
    let mut pendulum = VecEnv::new("pendulum", 1, 0, 1).unwrap();
    pendulum.reset().unwrap();
    let nan = format!("{:#}", pendulum.step(&[f32::NAN]).unwrap_err());
    assert!(nan.contains("NaN"), "{nan}");
}

/// The calling thread's CPU time so far, from Linux's scheduler statistics.
fn cpu_time() -> std::time::Duration {
    let stat = std::fs::read_to_string("/proc/thread-self/schedstat").unwrap();
    std::time::Duration::from_nanos(stat.split_whitespace().next().unwrap().parse().unwrap())
}

#[test]
fn waiting_for_a_slow_copy_leaves_the_cores_free() {
    // Copy 0 sleeps 20 ms per step and copy 1 500 ms: the caller (this thread) takes copy 0, the worker
    // copy 1 meanwhile, and the caller must then wait for it asleep (after 20 ms of polling), not poll a
    // core for 480 ms.
    let copies = vec![Faulty::boxed(usize::MAX, 20), Faulty::boxed(usize::MAX, 500)];
    let mut vec_env = VecEnv::from_envs(copies, 0, 2).unwrap();
    let expected = {
        let mut single = VecEnv::new("cartpole", 2, 0, 1).unwrap();
        single.reset().unwrap();
        single.step(&[1.0, 0.0]).unwrap().observations.clone()
    };
    vec_env.reset().unwrap();
    let (cpu_before, started) = (cpu_time(), std::time::Instant::now());
    let observations = vec_env.step(&[1.0, 0.0]).unwrap().observations.clone();
    let (cpu, wall) = (cpu_time() - cpu_before, started.elapsed());
    assert_eq!(observations, expected);
    assert!(wall >= std::time::Duration::from_millis(500), "{wall:?}");
    assert!(cpu < std::time::Duration::from_millis(100), "{cpu:?} of CPU in a {wall:?} step");
}
