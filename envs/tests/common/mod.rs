//! What the conformance tests share: "close to Gymnasium" and the checks of one step against it.

use envs::Step;

/// Within `tolerance` relative to the expected value, or absolute where that is below 1.
pub fn close(actual: f64, expected: f64, tolerance: f64) -> bool {
    (actual - expected).abs() <= tolerance * expected.abs().max(1.0)
}

pub fn assert_observation(context: &str, actual: &[f32], expected: &[f32], tolerance: f64) {
    assert_eq!(actual.len(), expected.len(), "{context}: observation size");
    for (i, (&a, &e)) in actual.iter().zip(expected).enumerate() {
        assert!(
            close(a.into(), e.into(), tolerance),
            "{context}: observation[{i}] is {a}, Gymnasium has {e}\n  ours:      {actual:?}\n  gymnasium: {expected:?}"
        );
    }
}

/// What Gymnasium recorded for one step, besides `info`.
pub struct Recorded<'a> {
    pub observation: &'a [f32],
    pub reward: f64,
    pub terminated: bool,
    pub truncated: bool,
}

/// Our step agrees with Gymnasium's: observation and reward within `tolerance`, the flags exactly.
pub fn assert_step(
    context: &str,
    step: Step,
    observation: &[f32],
    expected: Recorded,
    tolerance: f64,
) {
    assert_observation(context, observation, expected.observation, tolerance);
    assert!(
        close(step.reward, expected.reward, tolerance),
        "{context}: reward {} vs Gymnasium's {}",
        step.reward,
        expected.reward
    );
    assert_eq!(step.terminated, expected.terminated, "{context}: terminated");
    assert_eq!(step.truncated, expected.truncated, "{context}: truncated");
}
