//! Benchmarks behind `densa bench`: correlation ([`corr`]), dense BA ([`ba`]), the
//! networks ([`net`]), ORB extraction ([`orb`]) and place recognition ([`place`]). Each times the library's production kernels on generated inputs.

pub mod ba;
pub mod corr;
pub mod net;
pub mod orb;
pub mod place;
