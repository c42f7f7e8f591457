//! The `pthink` package's library: glue that needs both the simulator and the runtime (the
//! CLI in `main.rs` only parses arguments and prints).

pub mod bench;
