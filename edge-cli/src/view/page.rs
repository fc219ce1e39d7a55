//! The page: `viewer.html` (layout and style) with `viewer.js` (the WebGL renderer) and the
//! scene as one JSON object inlined, binary arrays as base64. Nothing is loaded from outside
//! the file.

use super::scene::Scene;
use crate::error::{Error, Result};
use base64::Engine as _;
use serde_json::{json, Value};
use std::path::Path;

const TEMPLATE: &str = include_str!("viewer.html");
const SCRIPT: &str = include_str!("viewer.js");
const DATA_SLOT: &str = "/*IVGGT_DATA*/";
const SCRIPT_SLOT: &str = "/*IVGGT_SCRIPT*/";

/// The run's `summary.json`, if it has one yet (a run writes it periodically).
pub fn read_summary(out: &Path) -> Result<Option<Value>> {
    let p = out.join("summary.json");
    if !p.is_file() {
        return Ok(None);
    }
    let b = std::fs::read(&p).map_err(|e| Error::io("cannot read", &p, e))?;
    serde_json::from_slice(&b)
        .map(Some)
        .map_err(|e| Error::new(format!("{}: not valid JSON: {e}", p.display())))
}

fn b64(bytes: &[u8]) -> String {
    base64::engine::general_purpose::STANDARD.encode(bytes)
}

/// The scene as the page's JSON.
pub fn scene_json(s: &Scene, summary: Option<&Value>) -> Value {
    let f32s: Vec<u8> = s
        .positions
        .iter()
        .flatten()
        .flat_map(|v| v.to_le_bytes())
        .collect();
    let colors: Vec<u8> = s.colors.iter().flatten().copied().collect();
    let field = |k: &str| {
        summary
            .and_then(|v| v.get(k))
            .cloned()
            .unwrap_or(Value::Null)
    };
    json!({
        "height": s.height,
        "width": s.width,
        "frames": s.frames.iter().map(|(i, f)| json!({"frame": i, "file": f})).collect::<Vec<_>>(),
        "status": field("status"),
        "model": field("model"),
        "points": s.positions.len(),
        "stride": s.stride,
        "coloring": s.coloring,
        "center": s.center,
        "radius": s.radius,
        "extent": s.extent,
        "camera_scale": s.camera_scale,
        "positions": b64(&f32s),
        "colors": b64(&colors),
        "conf_rank": b64(&s.conf_rank),
        "frame_start": s.frame_start,
        "cameras": s.cameras,
        "previews": s.previews.iter().map(|(i, png)| json!({
            "frame": i,
            "src": format!("data:image/png;base64,{}", b64(png)),
        })).collect::<Vec<_>>(),
    })
}

/// The whole page.
pub fn render(s: &Scene, summary: Option<&Value>) -> String {
    // Inside <script>, "</script" or "<!--" in a string (a file name may hold anything) would
    // change how HTML parses the element; "\u003c" is the same JSON string without a "<".
    let data = scene_json(s, summary).to_string().replace('<', "\\u003c");
    TEMPLATE
        .replacen(SCRIPT_SLOT, SCRIPT, 1)
        .replacen(DATA_SLOT, &data, 1)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn page_is_self_contained_and_escapes_the_data() {
        let s = Scene {
            frames: vec![(0, "</script><!--<b>x.png".into())],
            frame_start: vec![0, 0],
            radius: 1.0,
            extent: 1.0,
            camera_scale: 1.0,
            stride: 1,
            ..Scene::default()
        };
        let html = render(&s, None);
        assert!(!html.contains(DATA_SLOT) && !html.contains(SCRIPT_SLOT));
        assert!(!html.contains("</script><!--") && html.contains("\\u003c/script>\\u003c!--"));
        assert_eq!(
            html.matches("</script>").count(),
            TEMPLATE.matches("</script>").count()
        );
        // Offline: nothing fetched from a network or another file.
        for remote in ["http://", "https://", "src=\"//", "import "] {
            assert!(!html.contains(remote), "{remote}");
        }
    }
}
