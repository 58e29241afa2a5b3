//! Writes a PPM of held-out synthetic clips (top) and their reconstructions (bottom):
//! `cargo run --release --example recon_preview -- MODEL.safetensors OUT.ppm`.
use anyhow::Context;
use candle_core::{Device, IndexOp};
use dw_tokenizer::{load_with_stored_config, synthetic};
use std::io::Write;

fn main() -> anyhow::Result<()> {
    let mut args = std::env::args().skip(1);
    let model = args.next().context("usage: recon_preview MODEL.safetensors OUT.ppm")?;
    let out = args.next().unwrap_or_else(|| "recon.ppm".into());
    let model = load_with_stored_config(model.as_ref(), &Device::Cpu)?;
    let (h, w) = (model.config().image_height, model.config().image_width);
    let clip = synthetic::clips(1_000_000, 1, 4, 40, (h, w), &Device::Cpu)?;
    let enc = model.encode(&clip)?;
    let recon = model.decode_codes(&enc.codes)?.clamp(-1f32, 1f32)?;
    let unquantized = model.decode_vectors(&enc.latents)?.clamp(-1f32, 1f32)?;
    println!(
        "psnr {:.2} dB with codes, {:.2} dB from the unquantized latents",
        dw_tokenizer::psnr(&recon, &clip)?,
        dw_tokenizer::psnr(&unquantized, &clip)?
    );
    let mut sheet = vec![0u8; 2 * h * 4 * w * 3];
    for (row, frames) in [clip, recon].iter().enumerate() {
        for t in 0..4 {
            let img = ((frames.i((0, t))? + 1.0)? * 127.5)?.to_vec3::<f32>()?;
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        sheet[((row * h + y) * 4 * w + t * w + x) * 3 + c] = img[c][y][x].round() as u8;
                    }
                }
            }
        }
    }
    let mut f = std::fs::File::create(&out)?;
    write!(f, "P6\n{} {}\n255\n", 4 * w, 2 * h)?;
    f.write_all(&sheet)?;
    Ok(())
}
