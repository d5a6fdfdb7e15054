//! This crate only holds the workspace's end-to-end tests (in `tests/`).
