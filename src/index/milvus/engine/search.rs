//! Searching a collection: one vector search with the prior's square as a scalar filter,
//! and the columns of its answer.

use super::*;

impl MilvusStore {
    pub(super) fn search_once(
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
                        let record: ImageRecord = serde_json::from_str(&json)
                            .context("a record row is not vgloc's JSON")?;
                        self.warn_if_bad(id as u64, &record);
                        Ok(Hit {
                            id: id as u64,
                            score,
                            record,
                        })
                    })
                    .collect()
            })
            .collect()
    }
}

impl MilvusStore {
    /// A row written before the geotag rules may break one: the first such row read back is
    /// a warning (the answer still goes out), later ones are logged at debug level.
    fn warn_if_bad(&self, id: u64, record: &ImageRecord) {
        let Err(e) = record.tag.check() else { return };
        if self
            .warned_bad_row
            .swap(true, std::sync::atomic::Ordering::Relaxed)
        {
            tracing::debug!("{}: row {id} holds an impossible geotag: {e}", self.url);
        } else {
            tracing::warn!(
                "{}: row {id} holds an impossible geotag: {e} (further ones at debug level; \
                 `vgloc check {}` lists them all)",
                self.url,
                self.url
            );
        }
    }
}

pub(super) fn long_column(cols: &[FieldColumn], name: &str) -> Result<Vec<i64>> {
    match cols.iter().find(|c| c.name == name).map(|c| &c.value) {
        Some(ValueVec::Long(v)) => Ok(v.clone()),
        _ => bail!("Milvus returned no integer column {name:?}"),
    }
}

pub(super) fn string_column(cols: &[FieldColumn], name: &str) -> Result<Vec<String>> {
    match cols.iter().find(|c| c.name == name).map(|c| &c.value) {
        Some(ValueVec::String(v)) => Ok(v.clone()),
        _ => bail!("Milvus returned no text column {name:?}"),
    }
}

/// A Milvus filter for the square around `prior` (Milvus 2.3 has no distance expression);
/// the circle is cut from it on our side.
pub(super) fn box_filter(p: &GeoPrior) -> String {
    format!(
        "east >= {} && east <= {} && north >= {} && north <= {}",
        p.east - p.radius_m,
        p.east + p.radius_m,
        p.north - p.radius_m,
        p.north + p.radius_m
    )
}
