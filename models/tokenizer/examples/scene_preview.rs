//! Writes a PPM contact sheet of synthetic clips: `cargo run --example scene_preview -- OUT.ppm`.
use dw_tokenizer::synthetic::Scene;
use std::io::Write;

fn main() -> anyhow::Result<()> {
    let out = std::env::args().nth(1).unwrap_or_else(|| "scenes.ppm".into());
    let (h, w, rows, cols) = (64, 128, 4, 4);
    let mut sheet = vec![0u8; rows * h * cols * w * 3];
    for r in 0..rows {
        let scene = Scene::random(r as u64);
        for c in 0..cols {
            let img = scene.render(c * 3, h, w);
            for y in 0..h {
                for x in 0..w {
                    for ch in 0..3 {
                        let v = (img[ch * h * w + y * w + x] * 255.0).round() as u8;
                        sheet[((r * h + y) * cols * w + c * w + x) * 3 + ch] = v;
                    }
                }
            }
        }
    }
    let mut f = std::fs::File::create(&out)?;
    write!(f, "P6\n{} {}\n255\n", cols * w, rows * h)?;
    f.write_all(&sheet)?;
    Ok(())
}
