//! The hand model's properties and the built-in hand (the golden comparison against smplx
//! is its own target, `golden`).

mod common;

mod builtin;
mod properties;
