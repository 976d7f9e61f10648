# vgloc retrieval service: `vgloc serve` on port 8080.
#
#   docker build -t vgloc .
#   docker run --rm -p 8080:8080 \
#     -v "$PWD/runs/demo/randomcnngem.vgdb:/data/db.vgdb:ro" \
#     -v "$PWD/runs/demo/tiny.onnx:/models/model.onnx:ro" vgloc
#
# The database and the model it was built with are mounted, not baked in: /data/db.vgdb and
# /models/model.onnx by default (VGLOC_DB, VGLOC_MODEL to change). The model's SHA-256 must
# match the one recorded in the database. Limits: VGLOC_* variables (config/default.toml).
# The backbone runs on onnxruntime (its library is in the image; VGLOC_RUNTIME=tract for
# the built-in runtime); /v1/info says which.

# ---- build: the same `cargo build --release` as CI, then the onnxruntime library fetched
# the way a user gets it (`vgloc runtime install onnxruntime`: the PyPI wheel's library)
FROM rust:1.95-slim-bookworm AS build
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-pip \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN cargo build --release --locked --bin vgloc \
    && strip target/release/vgloc
RUN VGLOC_CACHE=/opt/vgloc-cache target/release/vgloc runtime install onnxruntime

# ---- run: a slim image, a non-root user, no build tools
FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --no-create-home --shell /usr/sbin/nologin vgloc \
    && mkdir -p /data /models /etc/vgloc
COPY --from=build /src/target/release/vgloc /usr/local/bin/vgloc
# The faster runtime: `runtime = "auto"` (config/default.toml) picks it up from VGLOC_ORT_LIB.
COPY --from=build /opt/vgloc-cache/onnxruntime/libonnxruntime.so /usr/local/lib/vgloc/libonnxruntime.so
COPY config/default.toml /etc/vgloc/config.toml
ENV VGLOC_CONFIG=/etc/vgloc/config.toml \
    VGLOC_ORT_LIB=/usr/local/lib/vgloc/libonnxruntime.so \
    VGLOC_BIND=0.0.0.0:8080 \
    VGLOC_DB=/data/db.vgdb \
    VGLOC_MODEL=/models/model.onnx \
    VGLOC_LOG_FORMAT=json
VOLUME ["/data", "/models"]
USER 10001:10001
EXPOSE 8080
# Healthy = ready (model and database loaded). bash's /dev/tcp: no curl in the image.
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["bash", "-c", "exec 3<>/dev/tcp/127.0.0.1/8080 && printf 'GET /readyz HTTP/1.0\\r\\nHost: localhost\\r\\n\\r\\n' >&3 && head -n 1 <&3 | grep -q ' 200 '"]
# SIGTERM (docker stop) drains: in-flight requests finish, then the process exits.
STOPSIGNAL SIGTERM
ENTRYPOINT ["vgloc", "serve"]
