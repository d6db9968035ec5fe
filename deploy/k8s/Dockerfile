# The image the manifests run: every pointseek binary with its libtorch (CPU), on Debian.
#   docker build -f deploy/k8s/Dockerfile -t pointseek:latest .
# (Not built by CI: the manifests' schema check is. For CUDA, run deploy/bootstrap.sh --cuda.)
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends libhdf5-dev pkg-config python3-pip python3-venv \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
RUN deploy/bootstrap.sh --cpu && cargo build --release --locked --workspace --bins

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends libhdf5-103-1 ca-certificates \
    && rm -rf /var/lib/apt/lists/*
# The binaries find libtorch through the run path set at build time (deploy/torch-rpath.rs): the
# cache keeps the same path.
COPY --from=build /root/.cache/pointseek /root/.cache/pointseek
COPY --from=build /src/target/release/supervise /src/target/release/replay /src/target/release/learner \
    /src/target/release/actor /src/target/release/bridge /src/target/release/plot /usr/local/bin/
# The shipped models, the cpu preset's discriminator (reward.discriminator = "models/discriminator-cpu")
# among them: a relative path is found from the working directory or, failing that, from the
# source tree the binaries were built in (/src).
COPY --from=build /src/models /src/models
WORKDIR /src
EXPOSE 7447
CMD ["supervise", "--help"]
