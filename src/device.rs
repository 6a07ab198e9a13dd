//! Which device computes: `--device cpu | cuda | cuda:N`, with errors that say whether the build lacks
//! CUDA or the host lacks the card, and the card's free memory for the fit check at load
//! (`weights::Checkpoint::open`).

use candle_core::Device;

#[derive(Debug, thiserror::Error)]
pub enum DeviceError {
    #[error("unknown device {0:?} (expected cpu, cuda or cuda:N)")]
    Unknown(String),
    #[error("bad device ordinal in {0:?} (expected cuda:N with N a number)")]
    BadOrdinal(String),
    #[error(
        "{requested}: this echovla was built without CUDA; rebuild with `scripts/build-cuda.sh` \
         (cargo build --release --features cuda, see docs/cuda.md) or use --device cpu"
    )]
    NotCompiled { requested: String },
    #[error("{requested}: {reason}")]
    Unavailable { requested: String, reason: String },
}

/// Parses and opens a device.
pub fn open(spec: &str) -> Result<Device, DeviceError> {
    let spec = spec.trim();
    if spec.eq_ignore_ascii_case("cpu") {
        return Ok(Device::Cpu);
    }
    let Some(rest) = spec.strip_prefix("cuda") else {
        return Err(DeviceError::Unknown(spec.to_string()));
    };
    let ordinal = match rest {
        "" => 0,
        n => n
            .strip_prefix(':')
            .and_then(|n| n.parse::<usize>().ok())
            .ok_or_else(|| DeviceError::BadOrdinal(spec.to_string()))?,
    };
    if !candle_core::utils::cuda_is_available() {
        return Err(DeviceError::NotCompiled {
            requested: spec.to_string(),
        });
    }
    open_cuda(spec, ordinal)
}

#[cfg(feature = "cuda")]
fn open_cuda(spec: &str, ordinal: usize) -> Result<Device, DeviceError> {
    use candle_core::cuda_backend::cudarc::driver::CudaContext;
    let unavailable = |reason: String| DeviceError::Unavailable {
        requested: spec.to_string(),
        reason,
    };
    // Ask the driver first: "no device" and "no driver" read better than a failed context.
    let count = CudaContext::device_count().map_err(|e| {
        unavailable(format!(
            "the CUDA driver does not answer ({e}); is an NVIDIA driver installed that is new \
             enough for this CUDA 13 build (docs/cuda.md) and a GPU visible (nvidia-smi)?"
        ))
    })?;
    if ordinal >= count.max(0) as usize {
        return Err(unavailable(format!(
            "no such GPU: the driver sees {count} device(s)"
        )));
    }
    Device::new_cuda(ordinal).map_err(|e| unavailable(format!("cannot open the GPU: {e}")))
}

#[cfg(not(feature = "cuda"))]
fn open_cuda(spec: &str, _ordinal: usize) -> Result<Device, DeviceError> {
    Err(DeviceError::NotCompiled {
        requested: spec.to_string(),
    })
}

/// Free and total memory of a CUDA device in bytes; `None` on the CPU (or where unknown).
pub fn memory_info(device: &Device) -> Option<(usize, usize)> {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(d) = device {
        return d.cuda_stream().context().mem_get_info().ok();
    }
    let _ = device;
    None
}

/// The GPU's name (`NVIDIA H100 80GB HBM3`), or `cpu`.
pub fn name(device: &Device) -> String {
    #[cfg(feature = "cuda")]
    if let Device::Cuda(d) = device {
        return d
            .cuda_stream()
            .context()
            .name()
            .unwrap_or_else(|e| format!("cuda (name unknown: {e})"));
    }
    match device {
        Device::Cpu => "cpu".to_string(),
        other => format!("{:?}", other.location()),
    }
}

/// Waits for the device's queued work (a no-op on the CPU): for timings, and before tensors made on
/// one thread's stream are used from another (candle's CUDA device uses per-thread streams).
pub fn synchronize(device: &Device) -> candle_core::Result<()> {
    device.synchronize()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_opens_and_bad_specs_are_named() {
        assert!(matches!(open("cpu"), Ok(Device::Cpu)));
        assert!(matches!(open(" CPU "), Ok(Device::Cpu)));
        assert!(matches!(open("gpu"), Err(DeviceError::Unknown(_))));
        assert!(matches!(open("cuda:x"), Err(DeviceError::BadOrdinal(_))));
        assert!(matches!(open("cuda1"), Err(DeviceError::BadOrdinal(_))));
        assert!(memory_info(&Device::Cpu).is_none());
        assert_eq!(name(&Device::Cpu), "cpu");
    }

    #[cfg(not(feature = "cuda"))]
    #[test]
    fn cuda_without_the_feature_says_how_to_get_it() {
        for spec in ["cuda", "cuda:1"] {
            let err = open(spec).unwrap_err();
            assert!(matches!(err, DeviceError::NotCompiled { .. }), "{err}");
            let msg = err.to_string();
            assert!(
                msg.contains("--features cuda") && msg.contains(spec),
                "{msg}"
            );
        }
    }
}
