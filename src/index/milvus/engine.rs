//! [`MilvusStore`]: opening and creating the collections, searching with the geographic
//! prior, inserting.

use super::rows::{self, Header, CHUNK, HEADER_VERSION, ID, RECORD, VECTOR};
use super::MilvusUrl;
use crate::dataset::{check_same_zone, ImageRecord, UtmZone};
use crate::index::backend::{DescriptorStore, EngineUnavailable, GeoPrior, Hit, StoreFacts};
use crate::index::{Database, IndexSpec, PipelineBlob, SearchParams};
use anyhow::{anyhow, bail, ensure, Context, Result};
use milvus::client::{Client, ClientBuilder};
use milvus::data::FieldColumn;
use milvus::query::{QueryOptions, SearchOptions};
use milvus::value::{Value, ValueVec};
use std::future::Future;
use std::time::Duration;

mod push;
mod search;
use search::{box_filter, long_column, string_column};

/// Largest `limit` (and `limit + offset`) Milvus accepts.
const MAX_TOPK: usize = 16_384;
/// Bytes of vectors per insert request (Milvus's gRPC limit is 64 MB).
const INSERT_BYTES: usize = 16 << 20;
/// Time allowed for one call (a connection attempt included).
const RPC_TIMEOUT: Duration = Duration::from_secs(20);
/// Time allowed for building an index or loading a collection: the SDK polls Milvus with
/// short requests (each under [`RPC_TIMEOUT`]) until it is done, which takes minutes for
/// a large collection (an HNSW index over 200k vectors took longer than 20 s here).
const BUILD_TIMEOUT: Duration = Duration::from_secs(6 * 3600);

/// One SDK call, boxed so that it can run on the store's runtime.
type Call<T, E> = std::pin::Pin<Box<dyn Future<Output = Result<T, E>> + Send>>;

/// Reads see this client's own inserts at once (the SDK keeps their timestamp) and other
/// clients' inserts as soon as Milvus has applied them.
const READ_CONSISTENCY: i32 = milvus::proto::common::ConsistencyLevel::Session as i32;

/// How long `/readyz` waits for Milvus.
const READY_TIMEOUT: Duration = Duration::from_secs(3);

/// A database in a Milvus collection.
pub struct MilvusStore {
    url: MilvusUrl,
    client: Client,
    header: Header,
    pipeline: PipelineBlob,
    rt: Option<tokio::runtime::Runtime>,
    /// Whether a row with an impossible geotag was read back already (warned once).
    warned_bad_row: std::sync::atomic::AtomicBool,
}

impl Drop for MilvusStore {
    fn drop(&mut self) {
        // Dropping a runtime inside another one's async context would panic.
        if let Some(rt) = self.rt.take() {
            rt.shutdown_background();
        }
    }
}

/// An SDK error: [`EngineUnavailable`] for transport failures, a plain error otherwise.
fn engine_error(url: &MilvusUrl, e: impl std::fmt::Debug + std::fmt::Display) -> anyhow::Error {
    let debug = format!("{e:?}");
    let transport = [
        "Communication",
        "Grpc",
        "transport",
        "Unavailable",
        "DeadlineExceeded",
    ]
    .iter()
    .any(|w| debug.contains(w));
    if transport {
        anyhow::Error::new(EngineUnavailable {
            address: url.address.clone(),
            reason: e.to_string(),
        })
    } else {
        anyhow!("Milvus at {}: {e}", url.address)
    }
}

fn runtime() -> Result<tokio::runtime::Runtime> {
    tokio::runtime::Builder::new_multi_thread()
        .worker_threads(2)
        .thread_name("vgloc-milvus")
        .enable_all()
        .build()
        .context("starting the Milvus client runtime")
}

/// Runs `f` on `rt` and waits for it from any thread (inside an async context too).
fn run_on<T: Send + 'static>(
    rt: &tokio::runtime::Runtime,
    f: impl Future<Output = T> + Send + 'static,
) -> Result<T> {
    let (tx, rx) = std::sync::mpsc::channel();
    rt.spawn(async move {
        let _ = tx.send(f.await);
    });
    rx.recv()
        .map_err(|_| anyhow!("the Milvus client task ended"))
}

fn connect(rt: &tokio::runtime::Runtime, url: &MilvusUrl) -> Result<Client> {
    let endpoint = url.endpoint();
    let connected = run_on(rt, async move {
        ClientBuilder::new(endpoint)
            .timeout(RPC_TIMEOUT)
            .build()
            .await
    })?;
    connected.map_err(|e| {
        anyhow::Error::new(EngineUnavailable {
            address: url.address.clone(),
            reason: format!("cannot connect: {e}"),
        })
    })
}

impl MilvusStore {
    fn run<T: Send + 'static, E: std::fmt::Debug + std::fmt::Display + Send + 'static>(
        &self,
        f: impl FnOnce(Client) -> Call<T, E>,
    ) -> Result<T> {
        self.run_for(RPC_TIMEOUT, f)
    }

    /// Runs one call, [`EngineUnavailable`] when it has not answered within `limit`.
    fn run_for<T: Send + 'static, E: std::fmt::Debug + std::fmt::Display + Send + 'static>(
        &self,
        limit: Duration,
        f: impl FnOnce(Client) -> Call<T, E>,
    ) -> Result<T> {
        let rt = self.rt.as_ref().expect("runtime until drop");
        let call = f(self.client.clone());
        match run_on(rt, async move { tokio::time::timeout(limit, call).await })? {
            Ok(answer) => answer.map_err(|e| engine_error(&self.url, e)),
            Err(_) => Err(anyhow::Error::new(EngineUnavailable {
                address: self.url.address.clone(),
                reason: format!("no answer within {} s", limit.as_secs_f32()),
            })),
        }
    }

    /// Connects to an existing collection, reads its header and pipeline and loads it for
    /// search. Clear errors for an engine that does not answer and a missing collection.
    pub fn open(url: &MilvusUrl) -> Result<Self> {
        let rt = runtime()?;
        let client = connect(&rt, url)?;
        let (c, m) = (url.collection.clone(), url.meta_collection());
        let cl = client.clone();
        let exists = run_on(&rt, async move {
            Ok::<_, milvus::error::Error>((
                cl.has_collection(c.clone()).await?,
                cl.has_collection(m).await?,
            ))
        })?
        .map_err(|e| engine_error(url, e))?;
        match exists {
            (true, true) => {}
            (false, _) => bail!(
                "{url}: there is no collection {:?} on this Milvus; create it with `vgloc push \
                 --db FILE.vgdb --to {url}` or `vgloc index ... --out {url}`",
                url.collection
            ),
            (true, false) => bail!(
                "{url}: collection {:?} was not written by vgloc (it has no {:?} collection \
                 with the pipeline beside it)",
                url.collection,
                url.meta_collection()
            ),
        }
        let mut store = MilvusStore {
            url: url.clone(),
            client,
            header: Header {
                version: 0,
                vgloc_version: String::new(),
                dim: 0,
                metric: Default::default(),
                index_spec: String::new(),
                zone: None,
                pipeline_chunks: 0,
                pipeline_sha256: String::new(),
            },
            pipeline: PipelineBlob::from_json("null".into())?,
            rt: Some(rt),
            warned_bad_row: Default::default(),
        };
        store.load_collections()?;
        store.read_meta()?;
        Ok(store)
    }

    /// Loads both collections into the query nodes (needed before search or query).
    fn load_collections(&self) -> Result<()> {
        let (c, m) = (self.url.collection.clone(), self.url.meta_collection());
        self.run_for(BUILD_TIMEOUT, move |cl| {
            Box::pin(async move {
                cl.load_collection(m, None).await?;
                cl.load_collection(c, None).await
            })
        })
    }

    fn read_meta(&mut self) -> Result<()> {
        let m = self.url.meta_collection();
        let cols = self.run(move |cl| {
            Box::pin(async move {
                let opts = QueryOptions::new()
                    .output_fields(vec![ID.to_string(), CHUNK.to_string()])
                    .limit(MAX_TOPK as i64);
                cl.query(m, "id >= 0", &opts).await
            })
        })?;
        let ids = long_column(&cols, ID)?;
        let texts = string_column(&cols, CHUNK)?;
        let mut rows: Vec<(i64, String)> = ids.into_iter().zip(texts).collect();
        rows.sort_by_key(|r| r.0);
        let url = &self.url;
        let (first, rest) = rows
            .split_first()
            .with_context(|| format!("{url}: the header row is missing"))?;
        ensure!(first.0 == 0, "{url}: the header row is missing");
        let header: Header = serde_json::from_str(&first.1)
            .with_context(|| format!("{url}: reading the header row"))?;
        ensure!(
            header.version == HEADER_VERSION,
            "{url}: header version {} is not supported by this build (reads {HEADER_VERSION})",
            header.version
        );
        ensure!(
            rest.len() == header.pipeline_chunks
                && rest.iter().enumerate().all(|(i, r)| r.0 == i as i64 + 1),
            "{url}: {} of {} pipeline rows are present",
            rest.len(),
            header.pipeline_chunks
        );
        let json: String = rest.iter().map(|r| r.1.as_str()).collect();
        let pipeline = PipelineBlob::from_json(json)?;
        ensure!(
            pipeline.sha256() == header.pipeline_sha256,
            "{url}: the pipeline rows do not match the header's SHA-256 (a partial write?)"
        );
        self.header = header;
        self.pipeline = pipeline;
        Ok(())
    }

    /// The index spec the collection was built with.
    pub fn spec(&self) -> &str {
        &self.header.index_spec
    }

    /// The URL.
    pub fn url(&self) -> &MilvusUrl {
        &self.url
    }
}

impl MilvusStore {
    /// Inserts images under fresh ids (the engine holds them: `&self` is enough, and the
    /// server's searches go on meanwhile).
    fn insert_images(&self, records: Vec<ImageRecord>, descriptors: &[f32]) -> Result<Vec<u64>> {
        let dim = self.header.dim;
        ensure!(
            descriptors.len() == records.len() * dim,
            "{} descriptor values for {} images of dimension {dim}",
            descriptors.len(),
            records.len()
        );
        for r in &records {
            // Whatever the caller checked, nothing impossible goes into a collection.
            r.tag
                .check()
                .with_context(|| format!("{}: refusing {}", self.url, r.path.display()))?;
            self.check_zone(r)?;
        }
        // Ids other replicas cannot take: microseconds since 1970 times 1024 plus a
        // random part (pushed images keep their rows, far below).
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap_or_default()
            .as_micros() as i64;
        let salt = (std::process::id() as i64 ^ now.rotate_left(17)) & 1023;
        let ids: Vec<i64> = (0..records.len() as i64)
            .map(|i| (now + i) * 1024 + salt)
            .collect();
        let schema = rows::image_schema(&self.url.collection, dim)?;
        self.insert(&schema, &ids, &records, descriptors)?;
        Ok(ids.into_iter().map(|i| i as u64).collect())
    }
}

impl DescriptorStore for MilvusStore {
    fn facts(&self) -> StoreFacts {
        StoreFacts {
            dim: self.header.dim,
            metric: self.header.metric,
            pipeline: self.pipeline.clone(),
            index_type: self.header.index_spec.clone(),
        }
    }

    fn count(&self) -> Result<usize> {
        let c = self.url.collection.clone();
        let opts = QueryOptions::new().consistency_level(READ_CONSISTENCY);
        let n =
            self.run(move |cl| Box::pin(async move { cl.count_with_expr(c, "", &opts).await }))?;
        Ok(n as usize)
    }

    fn memory_bytes(&self) -> usize {
        0
    }

    /// With a prior: the square around it is filtered in Milvus, the circle here; the
    /// limit grows (×4, up to Milvus's 16 384) until `k` hits fall inside the circle or the
    /// square holds no more, so the answer is the top `k` of the circle (exact for FLAT).
    fn search(
        &self,
        queries: &[f32],
        k: usize,
        params: &SearchParams,
        prior: Option<&GeoPrior>,
    ) -> Result<Vec<Vec<Hit>>> {
        let dim = self.header.dim;
        ensure!(
            queries.len().is_multiple_of(dim),
            "query descriptors of {} values do not fit dimension {dim}",
            queries.len()
        );
        ensure!(
            k <= MAX_TOPK,
            "k = {k} is over Milvus's limit of {MAX_TOPK}"
        );
        let Some(p) = prior else {
            return self.search_once(queries, k, params, None);
        };
        let mut limit = k;
        loop {
            let raw = self.search_once(queries, limit, params, Some(box_filter(p)))?;
            let exhausted = raw.iter().all(|l| l.len() < limit);
            let kept: Vec<Vec<Hit>> = raw
                .into_iter()
                .map(|l| {
                    l.into_iter()
                        .filter(|h| p.contains(&h.record.tag))
                        .take(k)
                        .collect()
                })
                .collect();
            if exhausted || limit >= MAX_TOPK || kept.iter().all(|l| l.len() >= k) {
                return Ok(kept);
            }
            limit = (limit * 4).min(MAX_TOPK);
        }
    }

    fn add(&mut self, records: Vec<ImageRecord>, descriptors: &[f32]) -> Result<Vec<u64>> {
        self.insert_images(records, descriptors)
    }

    fn add_shared(
        &self,
        records: Vec<ImageRecord>,
        descriptors: &[f32],
    ) -> Option<Result<Vec<u64>>> {
        Some(self.insert_images(records, descriptors))
    }

    fn zone(&self) -> Option<UtmZone> {
        self.header.zone
    }

    fn check_zone(&self, record: &ImageRecord) -> Result<()> {
        // The collection's zone stands for its images: the same rule as in RAM (zone
        // number and hemisphere).
        let mut collection = record.clone();
        collection.path = self.url.to_string().into();
        collection.tag.zone = self.header.zone;
        crate::dataset::check_same_zone([&collection, record]).map(|_| ())
    }

    /// Pages through the collection by id (Milvus returns query results in id order);
    /// refuses an answer whose size differs from `count(*)`.
    fn all_records(&self) -> Result<Vec<(u64, ImageRecord)>> {
        let total = self.count()?;
        let mut out: Vec<(u64, ImageRecord)> = Vec::with_capacity(total);
        let mut last = -1i64;
        loop {
            let c = self.url.collection.clone();
            let expr = format!("id > {last}");
            let cols = self.run(move |cl| {
                Box::pin(async move {
                    let opts = QueryOptions::new()
                        .consistency_level(READ_CONSISTENCY)
                        .output_fields(vec![ID.to_string(), RECORD.to_string()])
                        .limit(MAX_TOPK as i64);
                    cl.query(c, &expr, &opts).await
                })
            })?;
            let ids = long_column(&cols, ID)?;
            let recs = string_column(&cols, RECORD)?;
            if ids.is_empty() {
                break;
            }
            let mut batch: Vec<(i64, String)> = ids.into_iter().zip(recs).collect();
            batch.sort_by_key(|r| r.0);
            last = batch.last().map_or(last, |r| r.0);
            for (id, json) in batch {
                out.push((id as u64, serde_json::from_str(&json)?));
            }
        }
        ensure!(
            out.len() == total,
            "{}: read {} records of {total}",
            self.url,
            out.len()
        );
        Ok(out)
    }

    fn check_ready(&self) -> Result<()> {
        let c = self.url.collection.clone();
        self.run_for(READY_TIMEOUT, move |cl| {
            Box::pin(async move { cl.count(c).await })
        })
        .map(|_| ())
    }
}
