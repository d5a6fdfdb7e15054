//! What the conformance tests share: "close to Gymnasium" and its observation check.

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
