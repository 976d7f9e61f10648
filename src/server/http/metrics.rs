//! Prometheus metrics of the service, in their own registry (so that two servers in one
//! process, as in tests, do not share counters).

use prometheus::{
    Encoder, HistogramOpts, HistogramVec, IntCounterVec, IntGauge, IntGaugeVec, Opts, Registry,
    TextEncoder,
};

/// Upper bounds of the latency buckets, in seconds: 0.5 ms (a match on a small database) to
/// 30 s (the default request timeout).
const LATENCY_BUCKETS: [f64; 16] = [
    0.0005, 0.001, 0.0025, 0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 20.0,
    30.0,
];

/// Stages timed for every answered `POST /localize` (the `stage` label).
pub const STAGES: [&str; 4] = ["decode", "extract", "match", "total"];

/// Every series the service exports.
pub struct Metrics {
    registry: Registry,
    /// `vgloc_http_requests_total{route,method,status}`: answered requests.
    pub requests: IntCounterVec,
    /// `vgloc_stage_duration_seconds{stage}`: time per localization stage.
    pub stages: HistogramVec,
    /// `vgloc_seq_stage_duration_seconds{stage}`: the same stages for `POST /localize-seq`
    /// (a whole sequence of frames per observation).
    pub seq_stages: HistogramVec,
    /// `vgloc_http_requests_in_flight`: requests being handled now.
    pub in_flight: IntGauge,
    /// `vgloc_localize_admitted`: localization requests holding a slot (uploading, queued
    /// or being described).
    pub admitted: IntGauge,
    /// `vgloc_extractions_running`: images being decoded, described or matched now.
    pub extracting: IntGauge,
    /// `vgloc_ready`: 1 once the model and database are loaded, 0 before and while draining.
    pub ready: IntGauge,
    /// `vgloc_database_images`.
    pub db_images: IntGauge,
    /// `vgloc_database_memory_bytes`: descriptor bytes held in RAM.
    pub db_memory: IntGauge,
    /// `vgloc_descriptor_dim`.
    pub dim: IntGauge,
    /// `vgloc_sized_pipelines`: backbones compiled for other input sizes (test-time
    /// methods) held now.
    pub sized_pipelines: IntGauge,
    /// `vgloc_sized_pipeline_compilations`: such backbones compiled since start (grows only;
    /// steady when repeated requests hit the cache).
    pub sized_compiled: IntGauge,
    /// `vgloc_decoded_pixels_in_flight`: pixels of the images being decoded or held decoded
    /// now, charged against `limits.max_inflight_pixels`.
    pub decoded_pixels: IntGauge,
    /// `vgloc_database_images_added`: images added through `POST /v1/images` since start.
    pub db_added: IntGauge,
    /// `vgloc_model_info{model,aggregator,index_type,version,runtime}`: always 1; the labels carry
    /// the information (the usual Prometheus "info" pattern).
    pub info: IntGaugeVec,
    /// Client connections (`vgloc_connections_*`).
    pub conns: super::connections::ConnMetrics,
}

impl Metrics {
    /// Creates and registers every series.
    pub fn new() -> Self {
        let registry = Registry::new();
        let requests = IntCounterVec::new(
            Opts::new("vgloc_http_requests_total", "HTTP requests answered"),
            &["route", "method", "status"],
        )
        .expect("valid metric");
        let stages = HistogramVec::new(
            HistogramOpts::new(
                "vgloc_stage_duration_seconds",
                "Time spent per localization stage",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("valid metric");
        let seq_stages = HistogramVec::new(
            HistogramOpts::new(
                "vgloc_seq_stage_duration_seconds",
                "Time spent per sequence localization stage (POST /localize-seq)",
            )
            .buckets(LATENCY_BUCKETS.to_vec()),
            &["stage"],
        )
        .expect("valid metric");
        let gauge = |name: &str, help: &str| IntGauge::new(name, help).expect("valid metric");
        let m = Metrics {
            requests,
            stages,
            seq_stages,
            in_flight: gauge("vgloc_http_requests_in_flight", "Requests being handled"),
            admitted: gauge(
                "vgloc_localize_admitted",
                "Localization requests holding an admission slot",
            ),
            extracting: gauge(
                "vgloc_extractions_running",
                "Images being decoded, described or matched",
            ),
            ready: gauge("vgloc_ready", "1 when the model and database are loaded"),
            db_images: gauge("vgloc_database_images", "Images in the database"),
            db_memory: gauge(
                "vgloc_database_memory_bytes",
                "Bytes of descriptors held in RAM",
            ),
            dim: gauge("vgloc_descriptor_dim", "Descriptor dimension"),
            sized_pipelines: gauge(
                "vgloc_sized_pipelines",
                "Backbones compiled for other input sizes held in the cache",
            ),
            sized_compiled: gauge(
                "vgloc_sized_pipeline_compilations",
                "Backbones compiled for other input sizes since start",
            ),
            decoded_pixels: gauge(
                "vgloc_decoded_pixels_in_flight",
                "Decoded image pixels held by requests now (limits.max_inflight_pixels)",
            ),
            db_added: gauge(
                "vgloc_database_images_added",
                "Images added through POST /v1/images since start",
            ),
            info: IntGaugeVec::new(
                Opts::new("vgloc_model_info", "The loaded model, aggregator and index"),
                &["model", "aggregator", "index_type", "version", "runtime"],
            )
            .expect("valid metric"),
            conns: super::connections::ConnMetrics::register(&registry),
            registry,
        };
        let r = &m.registry;
        r.register(Box::new(m.requests.clone())).expect("unique");
        r.register(Box::new(m.stages.clone())).expect("unique");
        r.register(Box::new(m.seq_stages.clone())).expect("unique");
        for g in [
            &m.in_flight,
            &m.admitted,
            &m.extracting,
            &m.ready,
            &m.db_images,
            &m.db_memory,
            &m.dim,
            &m.sized_pipelines,
            &m.sized_compiled,
            &m.db_added,
            &m.decoded_pixels,
        ] {
            r.register(Box::new(g.clone())).expect("unique");
        }
        r.register(Box::new(m.info.clone())).expect("unique");
        // Histograms appear once observed; pre-create the stage series so that dashboards
        // see all four from the start.
        for s in STAGES {
            m.stages.with_label_values(&[s]);
            m.seq_stages.with_label_values(&[s]);
        }
        m
    }

    /// Counts one answered request.
    pub fn count(&self, route: &str, method: &str, status: u16) {
        self.requests
            .with_label_values(&[route, method, &status.to_string()])
            .inc();
    }

    /// Records the time of `stage`, in milliseconds.
    pub fn observe_ms(&self, stage: &str, ms: f64) {
        self.stages.with_label_values(&[stage]).observe(ms / 1e3);
    }

    /// Records the time of `stage` of a `POST /localize-seq`, in milliseconds.
    pub fn observe_seq_ms(&self, stage: &str, ms: f64) {
        self.seq_stages
            .with_label_values(&[stage])
            .observe(ms / 1e3);
    }

    /// The text exposition format.
    pub fn render(&self) -> String {
        let mut buf = Vec::new();
        TextEncoder::new()
            .encode(&self.registry.gather(), &mut buf)
            .expect("text encoding does not fail");
        String::from_utf8(buf).expect("the text format is UTF-8")
    }
}

impl Default for Metrics {
    fn default() -> Self {
        Self::new()
    }
}

/// A gauge incremented now and decremented when dropped, so that a cancelled request (timeout,
/// client gone) still gives its count back.
pub struct GaugeGuard(IntGauge);

impl GaugeGuard {
    /// Increments `g` until the guard is dropped.
    pub fn new(g: &IntGauge) -> Self {
        g.inc();
        GaugeGuard(g.clone())
    }
}

impl Drop for GaugeGuard {
    fn drop(&mut self) {
        self.0.dec();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn renders_every_series() {
        let m = Metrics::new();
        m.count("/localize", "POST", 200);
        m.observe_ms("extract", 12.0);
        m.info
            .with_label_values(&["tiny", "gem", "flat", "0", "tract"])
            .set(1);
        {
            let _g = GaugeGuard::new(&m.in_flight);
            assert_eq!(m.in_flight.get(), 1);
        }
        assert_eq!(m.in_flight.get(), 0);
        let text = m.render();
        for s in [
            "vgloc_http_requests_total{method=\"POST\",route=\"/localize\",status=\"200\"} 1",
            "vgloc_stage_duration_seconds_bucket{stage=\"extract\",le=\"0.025\"} 1",
            "vgloc_stage_duration_seconds_count{stage=\"total\"} 0",
            "vgloc_http_requests_in_flight 0",
            "vgloc_model_info{aggregator=\"gem\",index_type=\"flat\",model=\"tiny\",runtime=\"tract\",version=\"0\"} 1",
            "vgloc_descriptor_dim 0",
        ] {
            assert!(text.contains(s), "missing {s} in\n{text}");
        }
    }
}
