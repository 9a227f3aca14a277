# driftless: the localization service with its embedded default model.
#
#   bash scripts/container     # builds the base, the binary and this image, runs and checks it
#   DRIFTLESS_FRESH_BASE=1 bash scripts/container   # the same, the kept base image removed first
#
# No registry image can be pulled here, so the base is a Debian minbase of the host's release
# made by debootstrap (scripts/container, from the host's apt mirror) and imported as
# localhost/debian-minbase:CODENAME; scripts/container passes it as --build-arg BASE (the
# default below is the bookworm one). The binary is built on the host (`cargo build
# --release`: the same Debian, so the same glibc) and the ONNX Runtime library comes from
# the PyPI wheel (scripts/fetch-onnxruntime). The base's / must be 0755 for uid 10001;
# scripts/container checks the modes on the way to the binary in the built image.
#
# Ports: 50051 gRPC (driftless.v1.Localization, grpc.health.v1, reflection),
#        8080 HTTP (REST, /healthz, /readyz, /metrics, /openapi.json).
# Config: /etc/driftless/driftless.toml (deploy/driftless.toml; keys in docs/service.md),
#         DRIFTLESS_* environment variables and flags over it.
ARG BASE=localhost/debian-minbase:bookworm

# Stage 1: lay out the files, owned by root and read-only for everyone else.
FROM ${BASE} AS assemble
COPY target/release/driftless /out/usr/local/bin/driftless
COPY target/onnxruntime/libonnxruntime.so.1.31.1 /out/opt/driftless/lib/libonnxruntime.so.1.31.1
COPY models/ /out/opt/driftless/models/
COPY deploy/driftless.toml /out/etc/driftless/driftless.toml
RUN chmod -R a+rX,go-w /out && chmod 0755 /out/usr/local/bin/driftless

# Stage 2: the runtime, non-root.
FROM ${BASE}
COPY --from=assemble /out/ /
RUN groupadd --gid 10001 driftless \
 && useradd --uid 10001 --gid 10001 --no-create-home --shell /usr/sbin/nologin driftless
USER 10001:10001
ENV RUST_LOG=info
EXPOSE 50051 8080
HEALTHCHECK --interval=10s --timeout=3s --start-period=5s --retries=3 \
  CMD ["/usr/local/bin/driftless", "health"]
ENTRYPOINT ["/usr/local/bin/driftless"]
CMD ["serve", "--config", "/etc/driftless/driftless.toml"]
