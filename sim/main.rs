//! `stu-sim`: the star tracker emulator (being written; see issue 4).
fn main() {}
