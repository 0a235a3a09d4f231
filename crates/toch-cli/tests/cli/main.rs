//! The `toch-cli` binary, run as a user runs it. One test binary (one link, tests of all
//! modules scheduled together) rather than one per file.

mod common;

mod determinism;
mod export;
mod field;
mod hand_models;
mod hostile;
mod inspect;
mod interface;
mod interrupt;
mod mano;
mod pipeline;
