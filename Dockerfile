# syntax=docker/dockerfile:1
# taco-server image: gRPC on 0.0.0.0:50051, models/full.json, ONNX Runtime from PyPI.
#
#   docker build -t taco-server .
#   docker run --rm -p 50051:50051 taco-server                       # defaults
#   docker run --rm -p 50051:50051 taco-server --max-vehicles 64     # extra flags
#   docker run --rm -p 50051:50051 -e TACO_MODEL=/opt/taco/models/notraj.json taco-server
#
# The image targets linux/amd64: the ONNX Runtime library comes from the x86_64 wheel.
# BuildKit is needed (the default builder of current Docker) for the cache mounts.

# The wheel that scripts/test uses; its shared library needs no Python (and ort needs api >= 31).
ARG ORT_VERSION=1.32.0

# ---- ONNX Runtime: the shared library of the PyPI wheel onnxruntime==$ORT_VERSION -------------
# This stage uses pip download from PyPI, as scripts/test does, and makes no other binary
# download. Only onnxruntime/capi/lib*.so* is kept from the wheel.
FROM python:3.11-slim-bookworm AS ort
ARG ORT_VERSION
ENV PIP_DISABLE_PIP_VERSION_CHECK=1 PIP_ROOT_USER_ACTION=ignore PIP_NO_CACHE_DIR=1
RUN python -m pip download --quiet --no-deps --only-binary=:all: \
        --platform manylinux_2_28_x86_64 --implementation cp --python-version 3.11 --abi cp311 \
        "onnxruntime==${ORT_VERSION}" -d /wheels \
 && python -c "import glob, zipfile; \
w = glob.glob('/wheels/onnxruntime-${ORT_VERSION}-*.whl'); assert len(w) == 1, w; \
z = zipfile.ZipFile(w[0]); \
libs = [n for n in z.namelist() if n.startswith('onnxruntime/capi/lib') and '.so' in n]; \
assert libs, 'no shared libraries in ' + w[0]; \
z.extractall('/ort', members=libs)" \
 && test -f "/ort/onnxruntime/capi/libonnxruntime.so.${ORT_VERSION}"

# ---- builder: taco-server in release ------------------------------------------------------------
FROM rust:1.92-bookworm AS builder
# .cargo/config.toml builds for x86-64-v3 (AVX2 + FMA: the simulator's SIMD lanes). That is
# what the image gets by default. Pass --build-arg TARGET_CPU=x86-64 for older CPUs, or
# --build-arg TARGET_CPU=native for the build machine's own. This env variable overrides the
# config file's target.x86_64-unknown-linux-gnu.rustflags.
ARG TARGET_CPU=x86-64-v3
ENV CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C target-cpu=${TARGET_CPU}" \
    CARGO_TERM_COLOR=never
WORKDIR /src
# The whole workspace, less .dockerignore's exclusions. Cargo has to see every member of
# Cargo.toml's [workspace] members to resolve the workspace, even though only taco-server gets
# built. The proto build (proto/build.rs) uses protox, so there is no protoc to install.
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked -p taco-server --bin taco-server \
 && install -D -m 0755 target/release/taco-server /out/taco-server

# ---- runtime ------------------------------------------------------------------------------------
FROM debian:bookworm-slim
ARG ORT_VERSION
# libonnxruntime links libstdc++ (the slim image has it; this keeps that explicit).
RUN apt-get update \
 && apt-get install -y --no-install-recommends libstdc++6 \
 && rm -rf /var/lib/apt/lists/* \
 && groupadd --system --gid 10001 taco \
 && useradd --system --uid 10001 --gid taco --home-dir /nonexistent --no-create-home \
        --shell /usr/sbin/nologin taco
COPY --from=builder /out/taco-server /usr/local/bin/taco-server
COPY --from=ort /ort/onnxruntime/capi/ /opt/taco/lib/
# The models: X.json next to its X.onnx (full, full_grad, notraj).
COPY models/*.onnx models/*.json /opt/taco/models/
ENV ORT_DYLIB_PATH=/opt/taco/lib/libonnxruntime.so.${ORT_VERSION} \
    TACO_MODEL=/opt/taco/models/full.json \
    TACO_LISTEN=0.0.0.0:50051 \
    TACO_METRICS_LISTEN=0.0.0.0:9464 \
    RUST_LOG=info
WORKDIR /opt/taco
USER 10001:10001
# gRPC; Prometheus metrics on http://…:9464/metrics
EXPOSE 50051 9464
# On SIGTERM (docker stop) the server reports NOT_SERVING, drains and exits 0.
STOPSIGNAL SIGTERM
# This probes the gRPC health service (grpc.health.v1, service ""), using the server binary's
# own client. It uses port 50051, so if TACO_LISTEN moves the port, override it.
HEALTHCHECK --interval=30s --timeout=5s --start-period=20s --retries=3 \
    CMD ["taco-server", "health", "--addr", "127.0.0.1:50051"]
ENTRYPOINT ["taco-server"]
