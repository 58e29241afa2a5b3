use candle_core::{Device, Tensor, Var, DType};
use std::time::Instant;
fn t<F: FnMut() -> candle_core::Result<()>>(name: &str, n: usize, mut f: F) -> candle_core::Result<()> {
    f()?;
    let s = Instant::now();
    for _ in 0..n { f()?; }
    println!("{name}: {:.1} ms", s.elapsed().as_secs_f64() * 1e3 / n as f64);
    Ok(())
}
fn main() -> candle_core::Result<()> {
    let dev = Device::Cpu;
    for &(b, c, h, w) in &[(8usize, 32usize, 64usize, 128usize), (8, 64, 32, 64), (8, 128, 16, 32)] {
        let x = Var::from_tensor(&Tensor::randn(0f32, 1., (b, c, h, w), &dev)?)?;
        let k = Var::from_tensor(&Tensor::randn(0f32, 0.1, (c, c, 3, 3), &dev)?)?;
        let gy = Tensor::randn(0f32, 1., (b, c, h, w), &dev)?;
        let flops = 2.0 * 9.0 * (c * c * b * h * w) as f64;
        println!("shape {b}x{c}x{h}x{w}: {:.2} GFLOP per conv", flops / 1e9);
        t("fwd", 3, || { x.as_tensor().conv2d(&k, 1, 1, 1, 1)?; Ok(()) })?;
        t("fwd+bwd", 3, || { let y = x.as_tensor().conv2d(&k, 1, 1, 1, 1)?; (y * &gy)?.sum_all()?.backward()?; Ok(()) })?;
        t("convT input grad", 3, || { gy.conv_transpose2d(&k, 1, 0, 1, 1)?; Ok(()) })?;
        let kf = k.as_tensor().flip(&[2, 3])?.transpose(0, 1)?.contiguous()?;
        t("conv flipped input grad", 3, || { gy.conv2d(&kf, 1, 1, 1, 1)?; Ok(()) })?;
        t("kernel grad (candle)", 3, || { x.as_tensor().transpose(0, 1)?.conv2d(&gy.transpose(0, 1)?, 1, 1, 1, 1)?; Ok(()) })?;
        let _ = DType::F32;
    }
    Ok(())
}
