# syntax=docker/dockerfile:1
# taco-sim image: the simulator's command line (`taco-sim datagen`, `rollout`, `bench`, …) for
# the dataset Job of deploy/kubernetes/datagen-job.yaml. No ONNX Runtime and no model: datagen
# runs the simulator alone. Built from the repository root (the same context and .dockerignore
# as the root Dockerfile, which builds taco-server):
#
#   docker build -f deploy/taco-sim.Dockerfile -t taco-sim .
#   docker run --rm -v "$PWD/out:/data" taco-sim datagen --samples 100000 --seed 1 --out /data/d
#
# The image targets linux/amd64 (x86-64-v3 by default, as .cargo/config.toml; see TARGET_CPU).

# ---- builder: taco-sim in release ---------------------------------------------------------------
FROM rust:1.92-bookworm AS builder
# x86-64-v3: AVX2 + FMA, the simulator's f64x4 lanes. --build-arg TARGET_CPU=x86-64 for older
# CPUs (SSE2 pairs, slower), native for the build machine's own.
ARG TARGET_CPU=x86-64-v3
ENV CARGO_TARGET_X86_64_UNKNOWN_LINUX_GNU_RUSTFLAGS="-C target-cpu=${TARGET_CPU}" \
    CARGO_TERM_COLOR=never
WORKDIR /src
# Cargo needs every workspace member to resolve the workspace, even for one binary.
COPY . .
RUN --mount=type=cache,target=/usr/local/cargo/registry,sharing=locked \
    --mount=type=cache,target=/usr/local/cargo/git,sharing=locked \
    --mount=type=cache,target=/src/target,sharing=locked \
    cargo build --release --locked -p taco-sim-cli --bin taco-sim \
 && install -D -m 0755 target/release/taco-sim /out/taco-sim

# ---- runtime ------------------------------------------------------------------------------------
FROM debian:bookworm-slim
RUN groupadd --system --gid 10001 taco \
 && useradd --system --uid 10001 --gid taco --home-dir /nonexistent --no-create-home \
        --shell /usr/sbin/nologin taco
COPY --from=builder /out/taco-sim /usr/local/bin/taco-sim
WORKDIR /data
USER 10001:10001
ENTRYPOINT ["taco-sim"]
