//! What the host offers: the driver and GPUs (`nvidia-smi`), the CUDA libraries the loader knows
//! (`ldconfig -p`), and, once CUDA is up, the ones this process mapped (bundled or the host's).

use std::process::Command;

use serde_json::{json, Value};

const CUDA_LIBS: [&str; 6] = [
    "libcuda.so",
    "libcudart.so",
    "libcublas.so",
    "libcublasLt.so",
    "libcurand.so",
    "libnvrtc.so",
];

pub fn report() -> Value {
    json!({
        "nvidia_smi": nvidia_smi(),
        "ldconfig": ldconfig(),
        "ld_library_path": std::env::var("LD_LIBRARY_PATH").ok(),
        "cuda_visible_devices": std::env::var("CUDA_VISIBLE_DEVICES").ok(),
    })
}

fn run(cmd: &str, args: &[&str]) -> Result<String, String> {
    match Command::new(cmd).args(args).output() {
        Ok(out) if out.status.success() => Ok(String::from_utf8_lossy(&out.stdout).into_owned()),
        Ok(out) => Err(format!(
            "{cmd} exited with {}: {}",
            out.status,
            String::from_utf8_lossy(&out.stderr).trim()
        )),
        Err(e) => Err(format!("{cmd}: {e}")),
    }
}

fn nvidia_smi() -> Value {
    let fields = "name,driver_version,memory.total,memory.used,compute_cap,pci.bus_id";
    match run(
        "nvidia-smi",
        &[&format!("--query-gpu={fields}"), "--format=csv,noheader"],
    ) {
        Ok(text) => {
            let gpus: Vec<Value> = text
                .lines()
                .filter(|l| !l.trim().is_empty())
                .map(|line| {
                    let v: Vec<&str> = line.split(',').map(str::trim).collect();
                    let keys = fields.split(',');
                    Value::Object(
                        keys.zip(v)
                            .map(|(k, v)| (k.to_string(), json!(v)))
                            .collect(),
                    )
                })
                .collect();
            // The CUDA version the driver supports, from the banner.
            let cuda = run("nvidia-smi", &[]).ok().and_then(|banner| {
                banner
                    .split("CUDA Version:")
                    .nth(1)
                    .and_then(|s| s.split_whitespace().next())
                    .map(str::to_string)
            });
            json!({"gpus": gpus, "driver_cuda_version": cuda})
        }
        Err(e) => json!({"error": e}),
    }
}

fn ldconfig() -> Value {
    let text = run("ldconfig", &["-p"]).or_else(|_| run("/sbin/ldconfig", &["-p"]));
    match text {
        Ok(text) => {
            let found: Vec<&str> = text
                .lines()
                .map(str::trim)
                .filter(|l| CUDA_LIBS.iter().any(|lib| l.starts_with(lib)))
                .collect();
            json!({"cuda_entries": found})
        }
        Err(e) => json!({"error": e}),
    }
}

/// The CUDA shared objects mapped into this process (`/proc/self/maps`).
pub fn loaded_cuda_libraries() -> Value {
    let Ok(maps) = std::fs::read_to_string("/proc/self/maps") else {
        return json!(null);
    };
    let mut paths: Vec<&str> = maps
        .lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .filter(|p| {
            let file = p.rsplit('/').next().unwrap_or(p);
            CUDA_LIBS
                .iter()
                .any(|lib| file.starts_with(lib.trim_end_matches(".so")))
        })
        .collect();
    paths.sort_unstable();
    paths.dedup();
    json!(paths)
}
