//! Loader throughput bench: added with the data loader.
fn main() {}
