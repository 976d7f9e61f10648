//! Writing a database into Milvus: [`MilvusStore::push`] creates the collections (the
//! header row with the pipeline, the image rows), inserts in bounded requests, builds the
//! index and loads it.

use super::*;

impl MilvusStore {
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
        // Nothing impossible goes into a collection: an old file with bad rows is cleaned
        // first, before any collection is made.
        let rows = db.meta.records.iter().enumerate();
        let bad = crate::dataset::bad_rows(rows.map(|(i, r)| (i as u64, r)));
        if let Some((row, e)) = bad.first() {
            bail!(
                "{} rows hold geotags no database should hold (row {row}: {e}); `vgloc check \
                 --db FILE --out CLEAN` writes a copy without them",
                bad.len()
            );
        }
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
            warned_bad_row: Default::default(),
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
    pub(super) fn insert(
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
}
