//! The `pthink` package's library: glue that needs both the simulator and the runtime (the
//! CLI: `main.rs` parses the arguments, `cli/` holds each command's room).

pub mod bench;
