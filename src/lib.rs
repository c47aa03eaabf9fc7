//! The `blimp` binary's subcommands (`cmd`, one file each, named after the subcommand), as a
//! library so that the integration tests can call them; `main.rs` parses the command line and
//! dispatches here. The running system they start is the `runtime` crate.

pub mod cmd;
