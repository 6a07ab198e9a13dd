//! placeholder while the cold CUDA build runs; replaced by the GPU check.
fn main() {
    println!("{:?}", candle_core::Device::cuda_if_available(0).is_ok());
}
