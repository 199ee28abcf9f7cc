//! Outputs that would overwrite an input are refused before anything runs.

use std::path::PathBuf;

/// A path as the file system resolves it, for comparing an output with an input: the
/// canonical parent directory and the file name (the output need not exist yet).
pub fn resolved(path: &std::path::Path) -> Option<PathBuf> {
    if let Ok(p) = path.canonicalize() {
        return Some(p);
    }
    let name = path.file_name()?;
    let parent = match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.canonicalize().ok()?,
        _ => std::env::current_dir().ok()?,
    };
    Some(parent.join(name))
}

/// Refuse an output that would overwrite one of the inputs.
pub fn check_outputs_are_not_inputs(
    inputs: &[(&str, &std::path::Path)],
    outputs: &[(&str, Option<&std::path::Path>)],
) -> Result<(), String> {
    for (out_flag, out) in outputs {
        let Some(out) = out else { continue };
        let Some(out_resolved) = resolved(out) else {
            continue;
        };
        for (in_flag, input) in inputs {
            if resolved(input).as_ref() == Some(&out_resolved) {
                return Err(format!(
                    "{out_flag} {} is the same file as {in_flag} {}: it would overwrite the input; choose another path",
                    out.display(),
                    input.display()
                ));
            }
        }
    }
    Ok(())
}
