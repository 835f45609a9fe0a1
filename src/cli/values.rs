//! Parsers of flag values shared by several subcommands.

use viewbank::pipeline;

/// Parses `--resize WxH` (pixels, each side 1..=MAX_RESIZE_SIDE).
pub fn parse_resize(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = s
        .split_once(['x', 'X'])
        .ok_or_else(|| format!("expected WxH (e.g. 128x96), got `{s}`"))?;
    let w: u32 = w.parse().map_err(|_| format!("bad width in `{s}`"))?;
    let h: u32 = h.parse().map_err(|_| format!("bad height in `{s}`"))?;
    let max = pipeline::MAX_RESIZE_SIDE;
    if w == 0 || h == 0 || w > max || h > max {
        return Err(format!("--resize sizes must be 1..{max}, got `{s}`"));
    }
    Ok((w, h))
}
