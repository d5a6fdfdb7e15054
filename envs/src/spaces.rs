//! Observation and action spaces, as Gymnasium's `Box` and `Discrete`.
//!
//! Observations are always flat `f32` vectors. Actions are `f32` slices too: a continuous action is a vector
//! inside the box, a discrete action is one element holding the chosen index (`[1.0]` means action 1).
//! Image observations (Atari) are `u8` pixels in channel-major (CHW) order, each carried as an `f32`.

use rand::Rng;
use serde::Serialize;
use std::fmt;

/// A space of values an environment accepts or produces.
#[derive(Clone, Debug, PartialEq, Serialize)]
#[serde(tag = "kind", rename_all = "lowercase")]
pub enum Space {
    /// Real vectors with per-dimension bounds (`low` and `high` may be infinite).
    Box { shape: Vec<usize>, low: Vec<f32>, high: Vec<f32> },
    /// One of `n` choices, `0..n`.
    Discrete { n: usize },
    /// Images of `channels x height x width` pixels with values 0-255 (`u8`), channel-major (CHW): the flat
    /// index of channel c, row y, column x is `(c * height + y) * width + x`. Observations only.
    Image { channels: usize, height: usize, width: usize },
}

/// Which kind of space an algorithm needs; see [`crate::require_action_space`].
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum SpaceKind {
    Continuous,
    Discrete,
    Image,
}

impl fmt::Display for SpaceKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            SpaceKind::Continuous => "continuous (Box)",
            SpaceKind::Discrete => "discrete",
            SpaceKind::Image => "image",
        })
    }
}

impl Space {
    /// A box of `low.len()` dimensions.
    pub fn new_box(low: Vec<f32>, high: Vec<f32>) -> Space {
        assert_eq!(low.len(), high.len(), "box bounds of different lengths");
        Space::Box { shape: vec![low.len()], low, high }
    }

    /// A box with the same bounds in every dimension.
    pub fn uniform_box(dim: usize, low: f32, high: f32) -> Space {
        Space::new_box(vec![low; dim], vec![high; dim])
    }

    pub fn kind(&self) -> SpaceKind {
        match self {
            Space::Box { .. } => SpaceKind::Continuous,
            Space::Discrete { .. } => SpaceKind::Discrete,
            Space::Image { .. } => SpaceKind::Image,
        }
    }

    /// Length of the flat `f32` slice that carries one value of this space (1 for a discrete space).
    pub fn flat_dim(&self) -> usize {
        match self {
            Space::Box { low, .. } => low.len(),
            Space::Discrete { .. } => 1,
            Space::Image { channels, height, width } => channels * height * width,
        }
    }

    /// Writes a uniformly random value into `out` (`flat_dim` long). Boxes must have finite bounds.
    pub fn sample(&self, rng: &mut impl Rng, out: &mut [f32]) {
        match self {
            Space::Box { low, high, .. } => {
                for ((value, &lo), &hi) in out.iter_mut().zip(low).zip(high) {
                    assert!(lo.is_finite() && hi.is_finite(), "cannot sample an unbounded box");
                    *value = rng.random_range(lo..=hi);
                }
            }
            Space::Discrete { n } => out[0] = rng.random_range(0..*n) as f32,
            Space::Image { .. } => {
                for value in out.iter_mut() {
                    *value = f32::from(rng.random::<u8>());
                }
            }
        }
    }

    /// Checks that `action` is a value of this space; the error says what is wrong with it.
    pub fn check(&self, action: &[f32]) -> Result<(), String> {
        if action.len() != self.flat_dim() {
            return Err(format!(
                "expected {} value(s) for {self}, got {}",
                self.flat_dim(),
                action.len()
            ));
        }
        match self {
            Space::Box { .. } => match action.iter().position(|a| !a.is_finite()) {
                Some(i) => Err(format!("action[{i}] is {}", action[i])),
                None => Ok(()),
            },
            Space::Discrete { n } => {
                let a = action[0];
                if a.fract() == 0.0 && a >= 0.0 && (a as usize) < *n {
                    Ok(())
                } else {
                    Err(format!("{a} is not an action of {self}"))
                }
            }
            Space::Image { .. } => {
                Err(format!("{self} is an observation space, not an action space"))
            }
        }
    }
}

impl fmt::Display for Space {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Space::Discrete { n } => write!(f, "Discrete({n})"),
            Space::Image { channels, height, width } => {
                write!(f, "Image({channels}x{height}x{width} u8, CHW)")
            }
            Space::Box { shape, low, high, .. } => {
                let bound = |values: &[f32]| {
                    let first = values.first().copied().unwrap_or(0.0);
                    if values.iter().all(|&v| v == first) {
                        format!("{first}")
                    } else {
                        format!("{values:?}")
                    }
                };
                write!(f, "Box({}, {}, {:?})", bound(low), bound(high), shape)
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn discrete_check_rejects_out_of_range_and_fractional_actions() {
        let space = Space::Discrete { n: 3 };
        assert!(space.check(&[2.0]).is_ok());
        assert!(space.check(&[3.0]).is_err());
        assert!(space.check(&[-1.0]).is_err());
        assert!(space.check(&[0.5]).is_err());
        assert!(space.check(&[0.0, 1.0]).is_err());
    }

    #[test]
    fn box_sample_stays_inside_bounds_and_check_rejects_nan() {
        let space = Space::new_box(vec![-2.0, 0.0], vec![2.0, 0.5]);
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let mut value = [0.0; 2];
        for _ in 0..1000 {
            space.sample(&mut rng, &mut value);
            assert!((-2.0..=2.0).contains(&value[0]) && (0.0..=0.5).contains(&value[1]));
        }
        assert!(space.check(&[0.0, f32::NAN]).is_err());
        assert_eq!(space.to_string(), "Box([-2.0, 0.0], [2.0, 0.5], [2])");
        assert_eq!(Space::uniform_box(3, -1.0, 1.0).to_string(), "Box(-1, 1, [3])");
    }
}
