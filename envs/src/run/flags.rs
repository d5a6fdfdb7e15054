//! Value parsers for the hyperparameter flags, one per kind of value, so every crate refuses the same
//! nonsense with the same message (clap prints it as `error: invalid value '<v>' for '--<flag>': ...` and
//! exits with status 2, before anything is built or written).

fn number(text: &str) -> Result<f64, String> {
    match text.parse::<f64>() {
        Ok(value) if value.is_finite() => Ok(value),
        _ => Err(format!("expected a finite number, got `{text}`")),
    }
}

/// Any finite number (bounds, initial log values).
pub fn finite(text: &str) -> Result<f64, String> {
    number(text)
}

/// A finite number above 0 (learning rates, clip ranges, standard deviations, KL bounds).
pub fn positive(text: &str) -> Result<f64, String> {
    match number(text)? {
        value if value > 0.0 => Ok(value),
        _ => Err(format!("expected a number above 0, got {text}")),
    }
}

/// A finite number of at least 0 (loss weights).
pub fn non_negative(text: &str) -> Result<f64, String> {
    match number(text)? {
        value if value >= 0.0 => Ok(value),
        _ => Err(format!("expected a number of at least 0, got {text}")),
    }
}

/// A number in [0, 1] (discount factors, GAE's lambda).
pub fn unit_interval(text: &str) -> Result<f64, String> {
    match number(text)? {
        value if (0.0..=1.0).contains(&value) => Ok(value),
        _ => Err(format!("expected a number from 0 to 1, got {text}")),
    }
}

/// A number in (0, 1] (Polyak's tau: 0 would freeze the targets).
pub fn fraction(text: &str) -> Result<f64, String> {
    match number(text)? {
        value if value > 0.0 && value <= 1.0 => Ok(value),
        _ => Err(format!("expected a number above 0 and at most 1, got {text}")),
    }
}

/// A probability in [0, 1) (a dropout rate: 1 would drop every unit).
pub fn dropout_rate(text: &str) -> Result<f64, String> {
    match number(text)? {
        value if (0.0..1.0).contains(&value) => Ok(value),
        _ => Err(format!("expected a probability in [0, 1), got {text}")),
    }
}

/// A decay rate in [0, 1) (Adam's beta1: at 1 its moment would never move and its bias correction divide
/// by zero).
pub fn decay_rate(text: &str) -> Result<f64, String> {
    match number(text)? {
        value if (0.0..1.0).contains(&value) => Ok(value),
        _ => Err(format!("expected a decay rate in [0, 1), got {text}")),
    }
}

/// A period in env steps, or -1 for never (RL-X's `evaluation_frequency`).
pub fn period_or_never(text: &str) -> Result<i64, String> {
    match text.parse::<i64>() {
        Ok(value) if value == -1 || value >= 1 => Ok(value),
        _ => Err(format!(
            "expected a number of env steps (1 or more), or -1 for never, got `{text}`"
        )),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_parser_takes_its_range_and_names_what_is_right() {
        assert_eq!(positive("3e-4"), Ok(3e-4));
        assert!(positive("0").unwrap_err().contains("above 0"));
        assert!(positive("-1").is_err() && positive("inf").is_err() && positive("NaN").is_err());
        assert_eq!(non_negative("0"), Ok(0.0));
        assert!(non_negative("-0.1").is_err());
        assert_eq!(unit_interval("1"), Ok(1.0));
        assert!(unit_interval("5").unwrap_err().contains("from 0 to 1"));
        assert!(fraction("0").is_err() && fraction("1").is_ok());
        assert!(dropout_rate("1").is_err() && dropout_rate("0").is_ok());
        assert_eq!(finite("-20"), Ok(-20.0));
        assert!(finite("lots").unwrap_err().contains("`lots`"));
        assert_eq!(period_or_never("-1"), Ok(-1));
        assert!(period_or_never("0").is_err() && period_or_never("-2").is_err());
    }
}
