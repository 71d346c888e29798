//! Benchmarks behind `densa bench`: correlation ([`corr`]), dense BA ([`ba`]) and the
//! networks ([`net`]). Each times the library's production kernels on generated inputs.

pub mod ba;
pub mod corr;
pub mod net;
