//! `progress.csv`: one row per log step, one column per metric.
//!
//! Metrics can first appear late (evaluation returns, the first finished episode). When one does, the file
//! is rewritten with the wider header; otherwise rows are appended, so a crash loses nothing already logged.

use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::Write;
use std::path::{Path, PathBuf};

pub struct CsvLog {
    path: PathBuf,
    columns: Vec<String>,
    /// Every row so far, kept to rewrite the file when a column is added (a few hundred rows per run).
    rows: Vec<Vec<String>>,
}

impl CsvLog {
    pub fn create(path: &Path) -> Result<CsvLog> {
        File::create(path).with_context(|| format!("creating {}", path.display()))?;
        Ok(CsvLog {
            path: path.to_path_buf(),
            columns: vec!["global_step".into()],
            rows: Vec::new(),
        })
    }

    /// Continues an existing `progress.csv`, dropping rows after `global_step` (a resumed run logs them
    /// again from its checkpoint) and rewriting the file so it holds exactly what is kept.
    pub fn resume(path: &Path, global_step: u64) -> Result<CsvLog> {
        let text =
            std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
        let mut lines = text.lines();
        let columns: Vec<String> = match lines.next() {
            Some(header) if header.starts_with("global_step") => {
                header.split(',').map(String::from).collect()
            }
            _ => vec!["global_step".into()],
        };
        let rows: Vec<Vec<String>> = lines
            .map(|line| line.split(',').map(String::from).collect::<Vec<_>>())
            .filter(|row| {
                row.first().and_then(|s| s.parse::<u64>().ok()).is_some_and(|s| s <= global_step)
            })
            .collect();
        let log = CsvLog { path: path.to_path_buf(), columns, rows };
        log.rewrite()?;
        Ok(log)
    }

    fn rewrite(&self) -> Result<()> {
        let mut text = self.columns.join(",") + "\n";
        for row in &self.rows {
            // Rows from before a column existed are shorter: pad them.
            let padded: Vec<&str> = (0..self.columns.len())
                .map(|i| row.get(i).map(String::as_str).unwrap_or(""))
                .collect();
            text += &(padded.join(",") + "\n");
        }
        std::fs::write(&self.path, text).with_context(|| format!("writing {}", self.path.display()))
    }

    pub fn write_row(&mut self, step: u64, metrics: &BTreeMap<String, f64>) -> Result<()> {
        let new_columns: Vec<String> =
            metrics.keys().filter(|k| !self.columns.contains(k)).cloned().collect();
        let widened = !new_columns.is_empty();
        self.columns.extend(new_columns);
        let row: Vec<String> = self
            .columns
            .iter()
            .map(|column| match column.as_str() {
                "global_step" => step.to_string(),
                name => metrics.get(name).map(|v| v.to_string()).unwrap_or_default(),
            })
            .collect();
        self.rows.push(row);
        if widened || self.rows.len() == 1 {
            return self.rewrite();
        }
        let line = self.rows.last().map(|r| r.join(",")).unwrap_or_default() + "\n";
        OpenOptions::new()
            .append(true)
            .open(&self.path)
            .and_then(|mut f| f.write_all(line.as_bytes()))
            .with_context(|| format!("writing {}", self.path.display()))
    }
}
