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

    /// Creates the collections of `url` from `db` (every image with its row as id), indexed
    /// as `spec` (default: `db`'s own spec). An existing collection is refused unless
    /// `replace`, which drops it first.
    pub fn push(
        db: &Database,
        url: &MilvusUrl,
        spec: Option<IndexSpec>,
        replace: bool,
    ) -> Result<Self> {
        let spec = match spec {
            Some(s) => s,
            None => db.index_type().parse()?,
        };
        let params = rows::index_params(spec, db.meta.metric)?;
        let rt = runtime()?;
        let client = connect(&rt, url)?;
        let zone = check_same_zone(&db.meta.records)?;
        let json = db.meta.pipeline.json().to_string();
        let chunks = rows::chunks(&json);
        let header = Header {
            version: HEADER_VERSION,
            vgloc_version: env!("CARGO_PKG_VERSION").to_string(),
            dim: db.meta.dim,
            metric: db.meta.metric,
            index_spec: spec.to_string(),
            zone,
            pipeline_chunks: chunks.len(),
            pipeline_sha256: db.meta.pipeline.sha256(),
        };
        let store = MilvusStore {
            url: url.clone(),
            client,
            header: header.clone(),
            pipeline: db.meta.pipeline.clone(),
            rt: Some(rt),
        };
        let (c, m) = (url.collection.clone(), url.meta_collection());
        let (c2, m2) = (c.clone(), m.clone());
        let found = store.run(move |cl| {
            Box::pin(async move {
                Ok::<_, milvus::error::Error>((
                    cl.has_collection(c2).await?,
                    cl.has_collection(m2).await?,
                ))
            })
        })?;
        if found.0 || found.1 {
            if !replace {
                bail!(
                    "{url}: the collection exists already; pass --replace to drop and rewrite it"
                );
            }
            let (c3, m3) = (c.clone(), m.clone());
            store.run(move |cl| {
                Box::pin(async move {
                    if found.0 {
                        cl.drop_collection(c3).await?;
                    }
                    if found.1 {
                        cl.drop_collection(m3).await?;
                    }
                    Ok::<_, milvus::error::Error>(())
                })
            })?;
        }
        let image_schema = rows::image_schema(&c, db.meta.dim)?;
        let meta_schema = rows::meta_schema(&m)?;
        let mut meta_rows = vec![serde_json::to_string(&header)?];
        meta_rows.extend(chunks);
        let meta_cols = rows::meta_columns(&meta_schema, meta_rows);
        let (ms, m4) = (meta_schema.clone(), m.clone());
        let ims = image_schema.clone();
        store.run(move |cl| {
            Box::pin(async move {
                cl.create_collection(ims, None).await?;
                cl.create_collection(ms, None).await?;
                cl.insert(m4.clone(), meta_cols, None).await?;
                cl.flush(m4.clone()).await?;
                let flat = milvus::index::IndexParams::new(
                    format!("{VECTOR}_index"),
                    milvus::index::IndexType::Flat,
                    milvus::index::MetricType::L2,
                    Default::default(),
                );
                cl.create_index(m4, VECTOR, flat).await
            })
        })?;
        let vectors = db.descriptors();
        let ids: Vec<i64> = (0..db.len() as i64).collect();
        store.insert(&image_schema, &ids, &db.meta.records, &vectors)?;
        let c5 = c.clone();
        store.run_for(BUILD_TIMEOUT, move |cl| {
            Box::pin(async move {
                cl.flush(c5.clone()).await?;
                cl.create_index(c5, VECTOR, params).await
            })
        })?;
        store.load_collections()?;
        Ok(store)
    }

    /// Inserts rows in batches under the request size limit.
    fn insert(
        &self,
        schema: &milvus::schema::CollectionSchema,
        ids: &[i64],
        records: &[ImageRecord],
        vectors: &[f32],
    ) -> Result<()> {
        let dim = self.header.dim;
        let per = (INSERT_BYTES / (dim * 4 + 512)).max(1);
        for start in (0..ids.len()).step_by(per) {
            let end = (start + per).min(ids.len());
            let cols = rows::image_columns(
                schema,
                &ids[start..end],
                &records[start..end],
                &vectors[start * dim..end * dim],
            )?;
            let c = self.url.collection.clone();
            self.run(move |cl| Box::pin(async move { cl.insert(c, cols, None).await }))?;
        }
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

    fn search_once(
        &self,
        queries: &[f32],
        limit: usize,
        params: &SearchParams,
        filter: Option<String>,
    ) -> Result<Vec<Vec<Hit>>> {
        let dim = self.header.dim;
        let data: Vec<Value<'static>> = queries
            .chunks(dim)
            .map(|q| Value::from(q.to_vec()))
            .collect();
        let mut opts = SearchOptions::new()
            .consistency_level(READ_CONSISTENCY)
            .limit(limit)
            .output_fields(vec![RECORD.to_string()])
            .add_param("anns_field", VECTOR)
            .add_param("metric_type", rows::metric_name(self.header.metric))
            .add_param("nprobe", params.nprobe.to_string())
            .add_param("ef", params.ef_search.max(limit).to_string());
        if let Some(f) = filter {
            opts = opts.filter(f);
        }
        let c = self.url.collection.clone();
        let results = self.run(move |cl| {
            Box::pin(async move {
                let res = cl.search(c, data, Some(opts)).await?;
                // Owned copies: the results borrow the client.
                Ok::<_, milvus::error::Error>(
                    res.into_iter()
                        .map(|r| {
                            let ids: Vec<i64> =
                                r.id.iter()
                                    .map(|v| match v {
                                        Value::Long(x) => *x,
                                        _ => -1,
                                    })
                                    .collect();
                            (ids, r.score.clone(), r.field.clone())
                        })
                        .collect::<Vec<_>>(),
                )
            })
        })?;
        results
            .into_iter()
            .map(|(ids, scores, fields)| {
                let records = string_column(&fields, RECORD)?;
                ensure!(
                    records.len() == ids.len() && scores.len() == ids.len(),
                    "Milvus returned {} ids, {} scores and {} records",
                    ids.len(),
                    scores.len(),
                    records.len()
                );
                ids.into_iter()
                    .zip(scores)
                    .zip(records)
                    .map(|((id, score), json)| {
                        ensure!(id >= 0, "Milvus returned a non-integer or negative id");
                        Ok(Hit {
                            id: id as u64,
                            score,
                            record: serde_json::from_str(&json)
                                .context("a record row is not vgloc's JSON")?,
                        })
                    })
                    .collect()
            })
            .collect()
    }
}

fn long_column(cols: &[FieldColumn], name: &str) -> Result<Vec<i64>> {
    match cols.iter().find(|c| c.name == name).map(|c| &c.value) {
        Some(ValueVec::Long(v)) => Ok(v.clone()),
        _ => bail!("Milvus returned no integer column {name:?}"),
    }
}

fn string_column(cols: &[FieldColumn], name: &str) -> Result<Vec<String>> {
    match cols.iter().find(|c| c.name == name).map(|c| &c.value) {
        Some(ValueVec::String(v)) => Ok(v.clone()),
        _ => bail!("Milvus returned no text column {name:?}"),
    }
}

/// A Milvus filter for the square around `prior` (Milvus 2.3 has no distance expression);
/// the circle is cut from it on our side.
fn box_filter(p: &GeoPrior) -> String {
    format!(
        "east >= {} && east <= {} && north >= {} && north <= {}",
        p.east - p.radius_m,
        p.east + p.radius_m,
        p.north - p.radius_m,
        p.north + p.radius_m
    )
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
