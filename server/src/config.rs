//! Server configuration: every limit and knob, with its default, read from a TOML file and
//! overridden by command-line flags in `main.rs`.
