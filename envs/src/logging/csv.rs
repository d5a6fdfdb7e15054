//! `progress.csv`: one row per log step, one column per metric, written and read with the `csv` crate (so
//! a metric name with a comma or a quote, such as a socket client's `extraValueNames`, is quoted per RFC 4180
//! and never shifts a column).
//!
//! Metrics can first appear late (evaluation returns, the first finished episode). When one does, the file
//! is rewritten with the wider header; otherwise rows are appended, so a crash loses nothing already logged.
//! A rewrite (a new column, a resume) goes to a temporary file that is synced and then renamed over
//! `progress.csv`: a kill at any moment leaves the old file or the new one, never a truncated one.

use anyhow::{Context, Result};
use std::collections::BTreeMap;
use std::fs::OpenOptions;
use std::path::{Path, PathBuf};

pub struct CsvLog {
    path: PathBuf,
    columns: Vec<String>,
    /// Every row so far, kept to rewrite the file when a column is added (a few hundred rows per run).
    rows: Vec<Vec<String>>,
}

impl CsvLog {
    /// A new, empty `progress.csv`; an error (of kind `AlreadyExists`) if the file exists: the run folder
    /// belongs to another run.
    pub fn create(path: &Path) -> Result<CsvLog> {
        OpenOptions::new()
            .write(true)
            .create_new(true)
            .open(path)
            .with_context(|| format!("creating {}", path.display()))?;
        Ok(CsvLog {
            path: path.to_path_buf(),
            columns: vec!["global_step".into()],
            rows: Vec::new(),
        })
    }

    /// Continues an existing `progress.csv`, dropping rows after `global_step` (a resumed run logs them
    /// again from its checkpoint) and rewriting the file so it holds exactly what is kept. A missing file
    /// (a run folder that holds only its config.json so far) starts empty.
    pub fn resume(path: &Path, global_step: u64) -> Result<CsvLog> {
        if !path.exists() {
            return CsvLog::create(path);
        }
        let context = || format!("reading {}", path.display());
        let mut reader = csv::ReaderBuilder::new()
            .has_headers(false)
            .flexible(true)
            .from_path(path)
            .with_context(context)?;
        let mut records = reader.records();
        let columns: Vec<String> = match records.next().transpose().with_context(context)? {
            Some(header) if header.get(0) == Some("global_step") => {
                header.iter().map(String::from).collect()
            }
            _ => vec!["global_step".into()],
        };
        let mut rows = Vec::new();
        for record in records {
            let row: Vec<String> = record.with_context(context)?.iter().map(String::from).collect();
            if row.first().and_then(|s| s.parse::<u64>().ok()).is_some_and(|s| s <= global_step) {
                rows.push(row);
            }
        }
        let log = CsvLog { path: path.to_path_buf(), columns, rows };
        log.rewrite()?;
        Ok(log)
    }

    /// Writes the whole file anew: into `progress.csv.tmp`, synced, then renamed over `progress.csv`.
    fn rewrite(&self) -> Result<()> {
        let temporary = self.path.with_extension("csv.tmp");
        let context = || format!("writing {}", temporary.display());
        let mut writer =
            csv::WriterBuilder::new().flexible(true).from_path(&temporary).with_context(context)?;
        writer.write_record(&self.columns).with_context(context)?;
        for row in &self.rows {
            // Rows from before a column existed are shorter: pad them.
            let padded =
                (0..self.columns.len()).map(|i| row.get(i).map(String::as_str).unwrap_or(""));
            writer.write_record(padded).with_context(context)?;
        }
        let file = writer.into_inner().map_err(|e| e.into_error()).with_context(context)?;
        file.sync_all().with_context(context)?;
        std::fs::rename(&temporary, &self.path)
            .with_context(|| format!("renaming {} to {}", temporary.display(), self.path.display()))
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
        let context = || format!("writing {}", self.path.display());
        let file = OpenOptions::new().append(true).open(&self.path).with_context(context)?;
        let mut writer = csv::WriterBuilder::new().flexible(true).from_writer(file);
        writer.write_record(self.rows.last().expect("just pushed")).with_context(context)?;
        writer.flush().with_context(context)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_with_commas_and_quotes_keep_their_columns_through_a_resume() {
        let dir = std::env::temp_dir().join(format!("rlx-csv-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let path = dir.join("progress.csv");
        let mut log = CsvLog::create(&path).unwrap();
        let tricky = "env_info/a,b \"quoted\"";
        let metrics = |v: f64| BTreeMap::from([(tricky.to_string(), v), ("z".to_string(), -v)]);
        log.write_row(1000, &metrics(1.5)).unwrap();
        log.write_row(2000, &metrics(2.5)).unwrap();
        log.write_row(3000, &metrics(3.5)).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        assert!(text.starts_with("global_step,\"env_info/a,b \"\"quoted\"\"\",z\n"), "{text}");
        assert!(text.ends_with("2000,2.5,-2.5\n3000,3.5,-3.5\n"), "{text}");

        // A resume at step 2000 keeps two rows, with the tricky header whole, and appends after them.
        let mut log = CsvLog::resume(&path, 2000).unwrap();
        assert_eq!(log.columns, ["global_step", tricky, "z"]);
        assert_eq!(log.rows.len(), 2);
        log.write_row(3000, &metrics(4.5)).unwrap();
        let mut reader = csv::Reader::from_path(&path).unwrap();
        assert_eq!(reader.headers().unwrap().len(), 3);
        let cells: Vec<Vec<String>> =
            reader.records().map(|r| r.unwrap().iter().map(String::from).collect()).collect();
        assert_eq!(cells[2], ["3000", "4.5", "-4.5"]);
        std::fs::remove_dir_all(&dir).unwrap();
    }
}
