//! What a run prints: RL-X's box table of all metrics, or one progress line per log step.

use std::collections::BTreeMap;
use std::time::{Duration, SystemTime, UNIX_EPOCH};

/// `MM-DD HH:MM:SS` (UTC) for the start of log lines, as RL-X's logger dates them.
pub fn timestamp() -> String {
    let seconds = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0);
    let (days, time_of_day) = (seconds / 86_400, seconds % 86_400);
    let (_, month, day) = civil_from_days(days as i64);
    format!(
        "{month:02}-{day:02} {:02}:{:02}:{:02}",
        time_of_day / 3600,
        time_of_day / 60 % 60,
        time_of_day % 60
    )
}

/// Year, month and day of a count of days since 1970-01-01 (the proleptic Gregorian calendar, computed
/// through 400-year eras starting on March 1st, so leap days fall at the end of each year).
fn civil_from_days(days: i64) -> (i64, u32, u32) {
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let day_of_era = z.rem_euclid(146_097);
    let year_of_era =
        (day_of_era - day_of_era / 1460 + day_of_era / 36_524 - day_of_era / 146_096) / 365;
    let day_of_year = day_of_era - (365 * year_of_era + year_of_era / 4 - year_of_era / 100);
    let month_index = (5 * day_of_year + 2) / 153;
    let day = (day_of_year - (153 * month_index + 2) / 5 + 1) as u32;
    let month = if month_index < 10 { month_index + 3 } else { month_index - 9 } as u32;
    let year = year_of_era + era * 400 + i64::from(month <= 2);
    (year, month, day)
}

/// Prints `message` as a dated log line.
pub fn log_line(message: &str) {
    println!("[{}] {message}", timestamp());
}

/// Groups in RL-X's order; metrics of any other group (losses, gradients, ...) come after them.
const GROUP_ORDER: [&str; 5] = ["rollout", "eval", "env_info", "steps", "time"];

fn group_rank(tag: &str) -> usize {
    let group = tag.split('/').next().unwrap_or(tag);
    GROUP_ORDER.iter().position(|g| *g == group).unwrap_or(GROUP_ORDER.len())
}

/// A value as NumPy's `format_float_positional(v, trim="-")`: positional, no trailing zeros or dot.
fn positional(value: f64) -> String {
    format!("{value}")
}

/// RL-X's console table: a 30-character name column and a 14-character value column.
pub fn box_table(metrics: &BTreeMap<String, f64>) -> String {
    let mut rows: Vec<(&String, &f64)> = metrics.iter().collect();
    rows.sort_by_key(|(tag, _)| group_rank(tag));
    let mut out = format!("┌{}┬{}┐\n", "─".repeat(31), "─".repeat(16));
    for (tag, value) in rows {
        let value: String = positional(*value).chars().take(14).collect();
        out += &format!("│ {tag:<30}│ {value:<14} │\n");
    }
    out += &format!("└{}┴{}┘", "─".repeat(31), "─".repeat(16));
    out
}

/// `1:02:03` for durations, `-` when unknown.
pub fn clock(duration: Option<Duration>) -> String {
    match duration {
        Some(d) => {
            let s = d.as_secs();
            format!("{}:{:02}:{:02}", s / 3600, s / 60 % 60, s % 60)
        }
        None => "-".into(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calendar_dates_from_day_counts() {
        assert_eq!(civil_from_days(0), (1970, 1, 1));
        // 2000-02-29 (a leap day of a century year) and 2026-12-14.
        assert_eq!(civil_from_days(11_016), (2000, 2, 29));
        assert_eq!(civil_from_days(20_801), (2026, 12, 14));
    }

    #[test]
    fn box_table_orders_groups_like_rl_x_and_cuts_long_values() {
        let metrics = BTreeMap::from([
            ("loss/q_loss".to_string(), 0.5),
            ("time/sps".to_string(), 1234.0),
            ("rollout/episode_return".to_string(), -1.0 / 3.0),
        ]);
        let table = box_table(&metrics);
        let lines: Vec<&str> = table.lines().collect();
        assert_eq!(lines.len(), 5);
        assert!(
            lines[1].starts_with("│ rollout/episode_return        │ -0.33333333333 │"),
            "{table}"
        );
        assert!(lines[2].contains("time/sps") && lines[2].contains("1234 "), "{table}");
        assert!(lines[3].contains("loss/q_loss"), "{table}");
        assert!(lines.iter().all(|l| l.chars().count() == 50), "{table}");
    }
}
