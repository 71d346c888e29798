//! The application layer: what the `densa` command runs on top of the engine. Benchmarks of
//! the kernels and networks ([`bench`]).

pub mod bench;
