//! Subcommands that live outside main.rs.

pub mod fit;
