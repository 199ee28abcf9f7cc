//! Logging: `tracing` on stderr.

/// Set up `tracing` output on stderr at the level given by `STU_HIL_LOG` (default `info`),
/// coloured only when stderr (where the log goes) is a terminal and `NO_COLOR` is not set, so
/// a log redirected to a file or a pipe carries no escape codes.
pub fn init_logging() {
    use std::io::IsTerminal;
    let level = std::env::var("STU_HIL_LOG")
        .ok()
        .and_then(|l| l.parse::<tracing::Level>().ok())
        .unwrap_or(tracing::Level::INFO);
    let colour = std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none();
    let _ = tracing_subscriber::fmt()
        .with_max_level(level)
        .with_writer(std::io::stderr)
        .with_ansi(colour)
        .with_target(false)
        .try_init();
}
