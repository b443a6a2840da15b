//! Fleets in object storage: `drives.path: s3://bucket/prefix/` (and `gs://`, `az://`,
//! `file://`), through the `object_store` crate. Credentials, region and endpoint come from the
//! environment as each service's own tools read them (`AWS_ACCESS_KEY_ID`,
//! `AWS_SECRET_ACCESS_KEY`, `AWS_DEFAULT_REGION`, `AWS_ENDPOINT_URL`, ...), never from the
//! pipeline file.
//!
//! - [`list`] lists the fleet's prefix (every page of it) and `run::drive` groups the objects
//!   into drives as the local layouts do: one folder per drive, or one drive per stem.
//! - A drive handed to a worker is staged ([`stage`]): its objects are copied into a spool
//!   folder of this process, each read at the version the listing saw (`If-Match` its ETag),
//!   and the stages read the copies; the spool goes when the drive ends ([`unstage`]). A
//!   worker holds one drive at a time by default, so the spool holds about one drive per
//!   worker.
//! - Requests are retried with backoff on throttling, 5xx answers and broken connections, each
//!   with a timeout; an object that fails every try is named in the drive's quarantine
//!   ([`Staged::failed`]), and the drive goes on without it.
//! - An incremental run compares a drive's objects by their ETags and sizes (no bytes are read
//!   to decide that a drive is unchanged).

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex, OnceLock};
use std::time::Duration;

use futures::{StreamExt, TryStreamExt};
use object_store::path::Path as Key;
use object_store::{ClientOptions, GetOptions, ObjectStore, RetryConfig};
use serde::{Deserialize, Serialize};

/// How many times a request is retried (throttling, 5xx, a connection that breaks).
pub const RETRIES: usize = 6;
/// The time one request may take.
pub const REQUEST_TIMEOUT: Duration = Duration::from_secs(60);

/// Whether `path` names an object store (`scheme://...`) rather than a local folder.
pub fn is_url(path: &Path) -> bool {
    path.to_str().and_then(|s| s.split_once("://")).is_some_and(|(scheme, _)| {
        !scheme.is_empty() && scheme.chars().all(|c| c.is_ascii_alphanumeric() || c == '+' || c == '-' || c == '.')
    })
}

/// An object of a fleet, as listed.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct Object {
    /// Its key in the store.
    pub key: String,
    /// Its URL (`s3://bucket/prefix/drive/can.csv`), as messages and the manifest name it.
    pub url: String,
    /// Its path below the drive's folder (`can.csv`); in the `files` layout its name.
    pub rel: String,
    /// Its size.
    pub bytes: u64,
    /// Its ETag, if the store gives one.
    pub etag: Option<String>,
    /// Its modification time, ns since the Unix epoch.
    pub modified_ns: i64,
}

/// A drive in object storage: the fleet it belongs to and its objects.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct RemoteDrive {
    /// The fleet's URL (`drives.path`).
    pub fleet: String,
    /// Its objects, in key order.
    pub objects: Vec<Object>,
}

/// An object-store problem: the URL, and what the store said.
#[derive(Debug, thiserror::Error)]
#[error("{url}: {message}")]
pub struct StoreError {
    /// What was asked for.
    pub url: String,
    /// What went wrong.
    pub message: String,
}

impl StoreError {
    fn new(url: &str, e: impl std::fmt::Display) -> Self {
        Self { url: url.to_string(), message: e.to_string() }
    }
}

/// The process's runtime for the stores' requests (they are async; the workers wait on them).
fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("dashflow-store")
            .enable_all()
            .build()
            .expect("a runtime for object storage")
    })
}

/// Runs a store's request (a future) to its end on the process's runtime.
pub fn block_on<F: std::future::Future>(f: F) -> F::Output {
    runtime().block_on(f)
}

/// The client of a fleet URL for this process (one per bucket and scheme), and the URL's key
/// prefix.
pub fn client(url: &str) -> Result<(Arc<dyn ObjectStore>, Key), StoreError> {
    static CLIENTS: OnceLock<Mutex<BTreeMap<String, Arc<dyn ObjectStore>>>> = OnceLock::new();
    let parsed = url::Url::parse(url).map_err(|e| StoreError::new(url, e))?;
    let prefix = Key::from_url_path(parsed.path()).map_err(|e| StoreError::new(url, e))?;
    let root = format!("{}://{}", parsed.scheme(), parsed.host_str().unwrap_or(""));
    let mut clients = CLIENTS.get_or_init(Default::default).lock().expect("clients");
    if let Some(c) = clients.get(&root) {
        return Ok((c.clone(), prefix));
    }
    let store = build(&parsed).map_err(|e| StoreError::new(url, e))?;
    clients.insert(root, store.clone());
    Ok((store, prefix))
}

/// A store for the URL's scheme, configured from the environment.
fn build(url: &url::Url) -> Result<Arc<dyn ObjectStore>, object_store::Error> {
    let retry = RetryConfig { max_retries: RETRIES, retry_timeout: Duration::from_secs(300), ..Default::default() };
    let client = ClientOptions::new().with_timeout(REQUEST_TIMEOUT).with_connect_timeout(Duration::from_secs(10));
    Ok(match url.scheme() {
        "s3" | "s3a" => {
            let mut b = object_store::aws::AmazonS3Builder::from_env().with_url(url.as_str());
            let mut client = client;
            // The endpoint the AWS tools read; a local one (a test server, a MinIO on the LAN)
            // speaks plain HTTP.
            if let Ok(e) = std::env::var("AWS_ENDPOINT_URL") {
                client = client.with_allow_http(e.starts_with("http://"));
                b = b.with_endpoint(e);
            }
            Arc::new(b.with_retry(retry).with_client_options(client).build()?)
        }
        "gs" => Arc::new(
            object_store::gcp::GoogleCloudStorageBuilder::from_env()
                .with_url(url.as_str())
                .with_retry(retry)
                .with_client_options(client)
                .build()?,
        ),
        "az" | "abfs" | "abfss" | "azure" => Arc::new(
            object_store::azure::MicrosoftAzureBuilder::from_env()
                .with_url(url.as_str())
                .with_retry(retry)
                .with_client_options(client)
                .build()?,
        ),
        "file" => Arc::new(object_store::local::LocalFileSystem::new()),
        other => {
            return Err(object_store::Error::NotSupported {
                source: format!("no object store for `{other}://` (s3, gs, az and file are known)").into(),
            });
        }
    })
}

/// Every object under the fleet's prefix (all pages of the listing), in key order; also
/// remembered for [`was_listed`].
pub fn list(fleet: &str) -> Result<Vec<(Object, Vec<String>)>, StoreError> {
    let (store, prefix) = client(fleet)?;
    let metas = runtime()
        .block_on(async { store.list(Some(&prefix)).try_collect::<Vec<_>>().await })
        .map_err(|e| StoreError::new(fleet, e))?;
    let mut out: Vec<(Object, Vec<String>)> = metas
        .into_iter()
        .map(|m| {
            let parts: Vec<String> = m
                .location
                .prefix_match(&prefix)
                .map(|p| p.map(|c| c.as_ref().to_string()).collect())
                .unwrap_or_default();
            let rel = parts.join("/");
            let object = Object {
                url: format!("{}/{rel}", fleet.trim_end_matches('/')),
                key: m.location.to_string(),
                rel,
                bytes: m.size,
                etag: m.e_tag,
                modified_ns: m.last_modified.timestamp_nanos_opt().unwrap_or(0),
            };
            (object, parts)
        })
        .collect();
    out.sort_by(|a, b| a.0.key.cmp(&b.0.key));
    listed().lock().expect("listed").insert(fleet.to_string(), out.iter().map(|(o, _)| o.url.clone()).collect());
    Ok(out)
}

fn listed() -> &'static Mutex<BTreeMap<String, HashSet<String>>> {
    static LISTED: OnceLock<Mutex<BTreeMap<String, HashSet<String>>>> = OnceLock::new();
    LISTED.get_or_init(Default::default)
}

/// Whether the last listing of a fleet in this process had an object at `url` (an incremental
/// run asks it of the drives it recorded, to tell a drive that is gone from one left out).
pub fn was_listed(url: &str) -> bool {
    listed().lock().expect("listed").values().any(|s| s.contains(url))
}

/// Reads a whole (small) object: a drive's metadata file.
pub fn read_small(fleet: &str, object: &Object) -> Result<Vec<u8>, StoreError> {
    let (store, _) = client(fleet)?;
    let key = Key::from(object.key.as_str());
    runtime()
        .block_on(async {
            let r = store.get_opts(&key, GetOptions::default()).await?;
            r.bytes().await
        })
        .map(|b| b.to_vec())
        .map_err(|e| StoreError::new(&object.url, e))
}

/// A drive copied into its spool folder.
#[derive(Debug, Default)]
pub struct Staged {
    /// The spool folder: the drive's folder as its stages see it.
    pub dir: PathBuf,
    /// The objects that could not be read, each with why.
    pub failed: Vec<(Object, String)>,
    /// Bytes copied.
    pub bytes: u64,
}

/// The spool folder of a drive of this process (`name`: one path component).
pub fn spool_dir(name: &str) -> PathBuf {
    std::env::temp_dir().join(format!("dashflow-spool-{}", std::process::id())).join(name)
}

/// Copies a drive's objects into its spool folder, each at the version listed (`If-Match` its
/// ETag: an object rewritten since is a failure, not a mix of two versions). Objects are
/// streamed to disk, a few at once.
pub fn stage(name: &str, drive: &RemoteDrive) -> Staged {
    let dir = spool_dir(name);
    let _ = std::fs::remove_dir_all(&dir);
    let mut staged = Staged { dir: dir.clone(), ..Default::default() };
    let store = match client(&drive.fleet) {
        Ok((s, _)) => s,
        Err(e) => {
            staged.failed = drive.objects.iter().map(|o| (o.clone(), e.message.clone())).collect();
            return staged;
        }
    };
    let results = runtime().block_on(async {
        let copies = drive.objects.iter().map(|o| copy(store.clone(), o, dir.join(&o.rel)));
        futures::stream::iter(copies).buffered(4).collect::<Vec<_>>().await
    });
    for (o, r) in drive.objects.iter().zip(results) {
        match r {
            Ok(n) => staged.bytes += n,
            Err(e) => staged.failed.push((o.clone(), e)),
        }
    }
    staged
}

/// Streams one object to `dest`; returns the bytes written. A connection that breaks in the
/// middle of the object is resumed where it broke (a ranged request at the same ETag), up to
/// [`RETRIES`] times; each request is itself retried by the client.
async fn copy(store: Arc<dyn ObjectStore>, o: &Object, dest: PathBuf) -> Result<u64, String> {
    use tokio::io::AsyncWriteExt;
    let spool = |e: std::io::Error| format!("spool {}: {e}", dest.display());
    if let Some(parent) = dest.parent() {
        tokio::fs::create_dir_all(parent).await.map_err(spool)?;
    }
    let mut file = tokio::fs::File::create(&dest).await.map_err(spool)?;
    let key = Key::from(o.key.as_str());
    let (mut n, mut breaks) = (0u64, 0usize);
    loop {
        let range = (n > 0).then_some(object_store::GetRange::Offset(n));
        let opts = GetOptions { if_match: o.etag.clone(), range, ..Default::default() };
        let mut stream = store.get_opts(&key, opts).await.map_err(|e| e.to_string())?.into_stream();
        let broke = loop {
            match stream.next().await {
                Some(Ok(chunk)) => {
                    n += chunk.len() as u64;
                    file.write_all(&chunk).await.map_err(spool)?;
                }
                Some(Err(e)) => break Some(e),
                None => break None,
            }
        };
        match broke {
            _ if n == o.bytes => break,
            None => {
                return Err(format!("{n} bytes read of {} (the object changed, or its answer ended early)", o.bytes));
            }
            Some(e) if breaks >= RETRIES => {
                return Err(format!("broke {} times, last after {n} bytes: {e}", breaks + 1));
            }
            Some(e) => {
                breaks += 1;
                tracing::warn!(object = %o.url, bytes = n, "connection broke ({e}); resumed");
            }
        }
    }
    file.flush().await.map_err(spool)?;
    Ok(n)
}

/// Removes a drive's spool folder.
pub fn unstage(name: &str) {
    let dir = spool_dir(name);
    let _ = std::fs::remove_dir_all(&dir);
    // The process's spool folder goes with its last drive.
    if let Some(parent) = dir.parent() {
        let _ = std::fs::remove_dir(parent);
    }
}
