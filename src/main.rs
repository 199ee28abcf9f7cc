//! The `stu-hil` command line.
fn main() {}
