# Milvus Standalone (with its etcd and MinIO), two stateless vgloc replicas on one
# collection, and nginx in front. Before the first start, copy a database into Milvus once:
#   docker compose up -d milvus
#   docker compose run --rm vgloc-a push --db /data/db.vgdb --to milvus://milvus:19530/city --index HNSW32
#   docker compose up -d
# Then POST /localize to http://127.0.0.1:8080 (nginx spreads requests over both replicas).
# ./data holds db.vgdb (only for the push), ./models the model file the database was built with.
services:
  etcd:
    image: quay.io/coreos/etcd:v3.5.5
    environment:
      ETCD_AUTO_COMPACTION_MODE: revision
      ETCD_AUTO_COMPACTION_RETENTION: "1000"
      ETCD_QUOTA_BACKEND_BYTES: "4294967296"
    command: etcd -advertise-client-urls=http://127.0.0.1:2379 -listen-client-urls http://0.0.0.0:2379 --data-dir /etcd
    volumes: [etcd:/etcd]
  minio:
    image: minio/minio:RELEASE.2023-03-20T20-16-18Z
    environment:
      MINIO_ACCESS_KEY: minioadmin
      MINIO_SECRET_KEY: minioadmin
    command: minio server /minio_data
    volumes: [minio:/minio_data]
  milvus:
    image: milvusdb/milvus:v2.3.5
    command: ["milvus", "run", "standalone"]
    environment:
      ETCD_ENDPOINTS: etcd:2379
      MINIO_ADDRESS: minio:9000
    volumes: [milvus:/var/lib/milvus]
    depends_on: [etcd, minio]
  vgloc-a: &vgloc
    build: ..
    entrypoint: ["vgloc"]
    command: ["serve", "--db", "milvus://milvus:19530/city", "--model", "/models/model.onnx", "--bind", "0.0.0.0:8080"]
    environment:
      VGLOC_ADMIN_TOKEN_FILE: /run/secrets/admin_token
    secrets: [admin_token]
    volumes: ["./models:/models:ro", "./data:/data:ro"]
    depends_on: [milvus]
    restart: unless-stopped
  vgloc-b: *vgloc
  nginx:
    image: nginx:1.25-alpine
    volumes: ["./nginx.conf:/etc/nginx/conf.d/default.conf:ro"]
    ports: ["127.0.0.1:8080:80"]
    depends_on: [vgloc-a, vgloc-b]
secrets:
  admin_token:
    file: ./admin-token
volumes:
  etcd: {}
  minio: {}
  milvus: {}
