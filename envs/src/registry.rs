//! Names of the environments `envs` provides, and the checks an algorithm makes on them.

use crate::classic;
use crate::dmc;
use crate::env::{Env, EnvSpec, TimeLimit};
use crate::mujoco::{self, Version};
use crate::spaces::SpaceKind;
use anyhow::{bail, Context, Result};

/// One environment `envs` can make.
pub struct Registration {
    /// Gymnasium id, e.g. `CartPole-v1`.
    pub id: &'static str,
    /// Short name, e.g. `cartpole`.
    pub short_name: &'static str,
    /// Family shown by `envs list`, e.g. `classic control`.
    pub family: &'static str,
    new: fn() -> Result<Box<dyn Env>>,
}

fn boxed<E: Env + Default + 'static>() -> Result<Box<dyn Env>> {
    Ok(Box::new(E::default()))
}

/// A MuJoCo env of one Gymnasium version.
macro_rules! mujoco {
    ($id:literal, $short:literal, $env:ident, $version:ident) => {
        Registration {
            id: $id,
            short_name: $short,
            family: "mujoco",
            new: || mujoco::$env::make(Version::$version),
        }
    };
}

/// A DeepMind Control Suite task: its id is also its short name.
macro_rules! dmc {
    ($id:literal, $make:expr) => {
        Registration { id: $id, short_name: $id, family: "dm control", new: || $make }
    };
}

static REGISTRY: &[Registration] = &[
    Registration {
        id: "CartPole-v1",
        short_name: "cartpole",
        family: "classic control",
        new: boxed::<classic::CartPole>,
    },
    Registration {
        id: "Pendulum-v1",
        short_name: "pendulum",
        family: "classic control",
        new: boxed::<classic::Pendulum>,
    },
    Registration {
        id: "MountainCar-v0",
        short_name: "mountain-car",
        family: "classic control",
        new: boxed::<classic::MountainCar>,
    },
    Registration {
        id: "MountainCarContinuous-v0",
        short_name: "mountain-car-continuous",
        family: "classic control",
        new: boxed::<classic::MountainCarContinuous>,
    },
    Registration {
        id: "Acrobot-v1",
        short_name: "acrobot",
        family: "classic control",
        new: boxed::<classic::Acrobot>,
    },
    // Short names select v5, Gymnasium's current version; full ids select either.
    mujoco!("Humanoid-v5", "humanoid", Humanoid, V5),
    mujoco!("HalfCheetah-v5", "half-cheetah", HalfCheetah, V5),
    mujoco!("Hopper-v5", "hopper", Hopper, V5),
    mujoco!("Walker2d-v5", "walker2d", Walker2d, V5),
    mujoco!("Ant-v5", "ant", Ant, V5),
    mujoco!("Swimmer-v5", "swimmer", Swimmer, V5),
    mujoco!("Reacher-v5", "reacher", Reacher, V5),
    mujoco!("Pusher-v5", "pusher", Pusher, V5),
    mujoco!("InvertedPendulum-v5", "inverted-pendulum", InvertedPendulum, V5),
    mujoco!("InvertedDoublePendulum-v5", "inverted-double-pendulum", InvertedDoublePendulum, V5),
    mujoco!("HumanoidStandup-v5", "humanoid-standup", HumanoidStandup, V5),
    mujoco!("Humanoid-v4", "humanoid-v4", Humanoid, V4),
    mujoco!("HalfCheetah-v4", "half-cheetah-v4", HalfCheetah, V4),
    mujoco!("Hopper-v4", "hopper-v4", Hopper, V4),
    mujoco!("Walker2d-v4", "walker2d-v4", Walker2d, V4),
    mujoco!("Ant-v4", "ant-v4", Ant, V4),
    mujoco!("Swimmer-v4", "swimmer-v4", Swimmer, V4),
    mujoco!("Reacher-v4", "reacher-v4", Reacher, V4),
    mujoco!("InvertedPendulum-v4", "inverted-pendulum-v4", InvertedPendulum, V4),
    mujoco!("InvertedDoublePendulum-v4", "inverted-double-pendulum-v4", InvertedDoublePendulum, V4),
    mujoco!("HumanoidStandup-v4", "humanoid-standup-v4", HumanoidStandup, V4),
    dmc!("dmc/cartpole-balance", dmc::Cartpole::make("cartpole-balance", false, false)),
    dmc!(
        "dmc/cartpole-balance_sparse",
        dmc::Cartpole::make("cartpole-balance_sparse", false, true)
    ),
    dmc!("dmc/cartpole-swingup", dmc::Cartpole::make("cartpole-swingup", true, false)),
    dmc!("dmc/cartpole-swingup_sparse", dmc::Cartpole::make("cartpole-swingup_sparse", true, true)),
    dmc!("dmc/cheetah-run", dmc::Cheetah::make()),
    dmc!("dmc/walker-stand", dmc::Walker::make("walker-stand", 0.0)),
    dmc!("dmc/walker-walk", dmc::Walker::make("walker-walk", 1.0)),
    dmc!("dmc/walker-run", dmc::Walker::make("walker-run", 8.0)),
    dmc!("dmc/hopper-stand", dmc::Hopper::make("hopper-stand", false)),
    dmc!("dmc/hopper-hop", dmc::Hopper::make("hopper-hop", true)),
    dmc!("dmc/reacher-easy", dmc::Reacher::make("reacher-easy", 0.05)),
    dmc!("dmc/reacher-hard", dmc::Reacher::make("reacher-hard", 0.015)),
    dmc!("dmc/finger-spin", dmc::Finger::make()),
    dmc!("dmc/ball_in_cup-catch", dmc::BallInCup::make()),
    dmc!("dmc/pendulum-swingup", dmc::Pendulum::make()),
];

/// Every environment `envs` can make, in `envs list` order.
pub fn registered() -> &'static [Registration] {
    REGISTRY
}

/// Names compare without case, `-` or `_`: `CartPole-v1`, `cartpole_v1` and `CARTPOLE-V1` are one name.
pub(crate) fn normalized(name: &str) -> String {
    name.chars().filter(|c| *c != '-' && *c != '_').flat_map(char::to_lowercase).collect()
}

/// Finds an environment by Gymnasium id or short name.
pub fn lookup(name: &str) -> Result<&'static Registration> {
    let wanted = normalized(name);
    if let Some(found) =
        REGISTRY.iter().find(|r| normalized(r.id) == wanted || normalized(r.short_name) == wanted)
    {
        return Ok(found);
    }
    let known: Vec<String> =
        REGISTRY.iter().map(|r| format!("{} ({})", r.short_name, r.id)).collect();
    bail!(
        "unknown env `{name}`; known envs: {}, and socket (an env served by a client over TCP)",
        known.join(", ")
    )
}

/// Makes an environment by Gymnasium id or short name, with its time limit and action check, as
/// Gymnasium's `gymnasium.make` does.
pub fn make(name: &str) -> Result<Box<dyn Env>> {
    if normalized(name) == crate::socket::SOCKET_ENV_ID {
        bail!("`socket` envs are served by clients over TCP: give `--env socket` (with --port, --ip) to an algorithm crate, or make them with `EnvArgs::make_vec` or `envs::socket::make_socket_envs`");
    }
    if let Some(id) = atari_id(name) {
        return make_atari(&id);
    }
    let registration = lookup(name)?;
    let env = (registration.new)().with_context(|| format!("making env `{}`", registration.id))?;
    Ok(Box::new(TimeLimit::new(env)))
}

/// `ALE/<Game>-v5` (any case of the `ALE/` prefix) as its canonical id, for any name that asks for Atari.
fn atari_id(name: &str) -> Option<String> {
    let (prefix, rest) = name.split_at_checked(4)?;
    prefix.eq_ignore_ascii_case("ale/").then(|| format!("ALE/{rest}"))
}

#[cfg(feature = "atari")]
fn make_atari(id: &str) -> Result<Box<dyn Env>> {
    let env = crate::atari::make(id).with_context(|| format!("making env `{id}`"))?;
    Ok(Box::new(TimeLimit::new(env)))
}

#[cfg(not(feature = "atari"))]
fn make_atari(id: &str) -> Result<Box<dyn Env>> {
    bail!(
        "env `{id}` is an Atari game: Atari needs the `atari` feature (the GPL-2.0 Arcade Learning \
         Environment, compiled from source), e.g. `cargo run --release -p ppo --features atari -- --env {id}`"
    )
}

/// Fails with a message naming the env and its image observations unless they are flat vectors: `algorithm`
/// has MLP networks only.
pub fn require_vector_observations(spec: &EnvSpec, algorithm: &str) -> Result<()> {
    if spec.observation_space.kind() == SpaceKind::Image {
        bail!(
            "env `{}` has image observations ({}); {algorithm} has MLP networks for vector observations \
             only: use ppo, whose CNN policy takes images",
            spec.id,
            spec.observation_space
        );
    }
    Ok(())
}

/// Fails with a message naming the env, its action space and what `algorithm` supports, unless the env's
/// actions are of the `supported` kind.
pub fn require_action_space(spec: &EnvSpec, supported: SpaceKind, algorithm: &str) -> Result<()> {
    let actual = spec.action_space.kind();
    if actual != supported {
        bail!(
            "env `{}` has a {actual} action space ({}); {algorithm} supports {supported} action spaces only",
            spec.id,
            spec.action_space
        );
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ids_and_short_names_resolve_to_the_same_env() {
        assert_eq!(lookup("CartPole-v1").unwrap().id, "CartPole-v1");
        assert_eq!(lookup("cartpole").unwrap().id, "CartPole-v1");
        assert_eq!(lookup("mountain_car_continuous").unwrap().id, "MountainCarContinuous-v0");
        assert_eq!(lookup("MountainCar").unwrap().id, "MountainCar-v0");
    }

    #[test]
    fn unknown_name_lists_the_known_ones() {
        let message = make("CartPole-v7").err().unwrap().to_string();
        assert!(message.contains("unknown env `CartPole-v7`"), "{message}");
        for registration in registered() {
            assert!(message.contains(registration.id), "{message}");
        }
    }

    #[test]
    fn wrong_action_space_names_env_space_and_algorithm() {
        let env = make("cartpole").unwrap();
        let message =
            require_action_space(env.spec(), SpaceKind::Continuous, "sac").unwrap_err().to_string();
        assert_eq!(
            message,
            "env `CartPole-v1` has a discrete action space (Discrete(2)); \
             sac supports continuous (Box) action spaces only"
        );
        let pendulum = make("pendulum").unwrap();
        assert!(require_action_space(pendulum.spec(), SpaceKind::Continuous, "sac").is_ok());
    }
}
