//! Content-addressed artifacts in an object store (`file://`, `s3://`, `memory://`): upload under the sha256 of the
//! bytes, download with hash verification into a local cache that later jobs on this machine reuse. The worker's
//! transfers and the coordinator's reads (`coordinator preview`) both go through this one client.

use crate::v1::ArtifactRef;
use object_store::path::Path as StorePath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use sha2::{Digest, Sha256};
use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

/// A downloaded, verified input artifact.
#[derive(Debug, Clone)]
pub struct InputFile {
    pub name: String,
    pub sha256: String,
    pub path: PathBuf,
}

pub struct Artifacts {
    stores: Mutex<HashMap<String, (Arc<dyn ObjectStore>, StorePath)>>,
    cache_dir: PathBuf,
}

/// A failed artifact operation: what was being done, and why it failed.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("artifact {what}: {detail}")]
pub struct ArtifactError {
    pub what: String,
    pub detail: String,
}

fn err(what: impl Into<String>, detail: impl ToString) -> ArtifactError {
    ArtifactError {
        what: what.into(),
        detail: detail.to_string(),
    }
}

pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

impl Artifacts {
    pub fn new(cache_dir: PathBuf) -> Result<Self, ArtifactError> {
        std::fs::create_dir_all(&cache_dir)
            .map_err(|e| err(format!("cache dir {}", cache_dir.display()), e))?;
        Ok(Self {
            stores: Mutex::new(HashMap::new()),
            cache_dir,
        })
    }

    /// Opens (once) the store behind a URL; returns it with the URL's path as prefix.
    fn store(&self, url: &str) -> Result<(Arc<dyn ObjectStore>, StorePath), ArtifactError> {
        let mut stores = self.stores.lock().unwrap_or_else(|e| e.into_inner());
        if let Some(s) = stores.get(url) {
            return Ok(s.clone());
        }
        let parsed = url::Url::parse(url).map_err(|e| err(format!("store url `{url}`"), e))?;
        let (store, prefix) = object_store::parse_url_opts(&parsed, std::env::vars())
            .map_err(|e| err(format!("store `{url}`"), e))?;
        let entry = (Arc::from(store), prefix);
        stores.insert(url.to_string(), entry.clone());
        Ok(entry)
    }

    /// Uploads bytes under their hash (a no-op when the object is already there) and returns the reference.
    pub async fn put(
        &self,
        store_url: &str,
        name: &str,
        bytes: Vec<u8>,
    ) -> Result<ArtifactRef, ArtifactError> {
        let sha = sha256_hex(&bytes);
        let size = bytes.len() as u64;
        let (store, prefix) = self.store(store_url)?;
        let key = StorePath::from(
            format!("{}/cas/{}/{}", prefix.as_ref(), &sha[..2], sha).trim_start_matches('/'),
        );
        if store.head(&key).await.is_err() {
            store
                .put(&key, PutPayload::from(bytes))
                .await
                .map_err(|e| err(format!("upload of {name}"), e))?;
        }
        let uri = format!(
            "{}/cas/{}/{}",
            store_url.trim_end_matches('/'),
            &sha[..2],
            sha
        );
        Ok(ArtifactRef {
            name: name.to_string(),
            sha256: sha,
            size,
            uri,
        })
    }

    /// Returns a local path to a verified copy of the artifact, downloading it on a cache miss.
    pub async fn get(&self, a: &ArtifactRef) -> Result<InputFile, ArtifactError> {
        let path = self.cache_dir.join(&a.sha256);
        let input = InputFile {
            name: a.name.clone(),
            sha256: a.sha256.clone(),
            path: path.clone(),
        };
        if path.exists() {
            return Ok(input);
        }
        let url = url::Url::parse(&a.uri).map_err(|e| err(format!("uri `{}`", a.uri), e))?;
        let (store, key) = object_store::parse_url_opts(&url, std::env::vars())
            .map_err(|e| err(format!("uri `{}`", a.uri), e))?;
        let bytes = store
            .get(&key)
            .await
            .map_err(|e| err(format!("download of {}", a.uri), e))?
            .bytes()
            .await
            .map_err(|e| err(format!("download of {}", a.uri), e))?;
        let got = sha256_hex(&bytes);
        if got != a.sha256 {
            return Err(err(
                format!("{} ({})", a.name, a.uri),
                format!("hash mismatch: expected {}, got {got}", a.sha256),
            ));
        }
        write_atomically(&path, &bytes)
            .map_err(|e| err(format!("cache write {}", path.display()), e))?;
        Ok(input)
    }
}

fn write_atomically(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let tmp = path.with_extension(format!("tmp{}", std::process::id()));
    std::fs::write(&tmp, bytes)?;
    std::fs::rename(&tmp, path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn roundtrip_and_hash_check() {
        let dir = tempfile::tempdir().unwrap();
        let store_dir = dir.path().join("store");
        std::fs::create_dir_all(&store_dir).unwrap();
        let url = format!("file://{}", store_dir.display());
        let a = Artifacts::new(dir.path().join("cache")).unwrap();
        let r = a.put(&url, "blob", b"hello".to_vec()).await.unwrap();
        assert_eq!(r.sha256, sha256_hex(b"hello"));
        let f = a.get(&r).await.unwrap();
        assert_eq!(std::fs::read(&f.path).unwrap(), b"hello");
        // a corrupted object is refused
        let mut bad = r.clone();
        bad.sha256 = sha256_hex(b"other");
        let e = a.get(&bad).await.unwrap_err();
        assert!(e.to_string().contains("hash mismatch"), "{e}");
    }
}
