//! Offline resolution of a Hugging Face repo id (`Qwen/Qwen2.5-Omni-3B`) in the local hub cache, laid
//! out by `huggingface_hub` as `models--ORG--NAME/{refs/main, snapshots/<rev>/}`.

use std::path::PathBuf;

use super::WeightsError;

/// `$HF_HUB_CACHE`, else `$HF_HOME/hub`, else `~/.cache/huggingface/hub`.
pub fn hub_dir() -> Option<PathBuf> {
    if let Some(dir) = std::env::var_os("HF_HUB_CACHE") {
        return Some(PathBuf::from(dir));
    }
    if let Some(home) = std::env::var_os("HF_HOME") {
        return Some(PathBuf::from(home).join("hub"));
    }
    std::env::var_os("HOME").map(|h| PathBuf::from(h).join(".cache/huggingface/hub"))
}

/// `Some(snapshot dir)` when `repo_id` looks like `org/name` and is cached; `None` when it is not cached.
pub fn resolve_repo(repo_id: &str) -> Result<Option<PathBuf>, WeightsError> {
    let Some((org, name)) = repo_id.split_once('/') else {
        return Ok(None);
    };
    if org.is_empty() || name.is_empty() || name.contains('/') {
        return Ok(None);
    }
    let Some(hub) = hub_dir() else {
        return Ok(None);
    };
    let repo = hub.join(format!("models--{org}--{name}"));
    if !repo.is_dir() {
        return Ok(None);
    }
    let snapshots = repo.join("snapshots");
    let main_ref = repo.join("refs/main");
    if let Ok(rev) = std::fs::read_to_string(&main_ref) {
        let dir = snapshots.join(rev.trim());
        if dir.is_dir() {
            return Ok(Some(dir));
        }
    }
    // No usable refs/main: take the most recently modified snapshot.
    let entries = std::fs::read_dir(&snapshots).map_err(|source| WeightsError::Io {
        path: snapshots.clone(),
        source,
    })?;
    let newest = entries
        .filter_map(|e| e.ok())
        .filter(|e| e.path().is_dir())
        .max_by_key(|e| e.metadata().and_then(|m| m.modified()).ok())
        .map(|e| e.path());
    Ok(newest)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resolves_refs_main_then_newest_snapshot() {
        let tmp = tempfile::tempdir().unwrap();
        let repo = tmp.path().join("models--Org--Model");
        std::fs::create_dir_all(repo.join("snapshots/abc123")).unwrap();
        std::fs::create_dir_all(repo.join("refs")).unwrap();
        std::fs::write(repo.join("refs/main"), "abc123\n").unwrap();
        // The env var is process-global; this is the only test that sets it.
        std::env::set_var("HF_HUB_CACHE", tmp.path());
        let got = resolve_repo("Org/Model").unwrap().unwrap();
        assert_eq!(got, repo.join("snapshots/abc123"));
        std::fs::remove_file(repo.join("refs/main")).unwrap();
        let got = resolve_repo("Org/Model").unwrap().unwrap();
        assert_eq!(got, repo.join("snapshots/abc123"));
        assert!(resolve_repo("Org/Missing").unwrap().is_none());
        assert!(resolve_repo("not-a-repo-id").unwrap().is_none());
        std::env::remove_var("HF_HUB_CACHE");
    }
}
