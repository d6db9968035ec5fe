//! pointseek's one integration-test binary (one binary, so libtorch is linked once).
//! Each area of the system has its own module; tests that start real processes live here.

mod util;

mod bridge;
mod config;
mod discriminator;
mod eval;
mod faults;
mod fuzz;
mod inference;
mod multihost;
mod nets;
mod readme;
mod reference;
mod replay;
mod scripts;
mod sim;
mod supervised;
mod torch;
mod train;
