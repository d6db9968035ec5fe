# The image the manifests run: every pointseek binary with its libtorch (CPU), on Debian.
#   docker build -f deploy/k8s/Dockerfile -t pointseek:latest .
# (Not built by CI: the manifests' schema check is. For CUDA, run deploy/bootstrap.sh --cuda.)
FROM rust:1.95-bookworm AS build
RUN apt-get update && apt-get install -y --no-install-recommends libhdf5-dev pkg-config python3-pip python3-venv \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /src
COPY . .
# libtorch in a world-readable cache (not /root, which the pods' uid cannot enter).
ENV POINTSEEK_CACHE=/opt/pointseek
RUN deploy/bootstrap.sh --cpu && cargo build --release --locked --workspace --bins

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends libhdf5-103-1 ca-certificates \
    && rm -rf /var/lib/apt/lists/*
# The binaries find libtorch through the run path set at build time (deploy/torch-rpath.rs): the
# cache keeps the same path.
COPY --from=build /opt/pointseek /opt/pointseek
COPY --from=build /src/target/release/supervise /src/target/release/replay /src/target/release/learner \
    /src/target/release/actor /src/target/release/bridge /src/target/release/plot /usr/local/bin/
# The shipped models, the cpu preset's discriminator (reward.discriminator = "models/discriminator-cpu")
# among them: a relative path is found from the working directory or, failing that, from the
# source tree the binaries were built in (/src).
COPY --from=build /src/models /src/models
WORKDIR /src
# The uid the manifests run as (runAsUser 10001): it owns nothing in the image, which the pods
# mount read-only; HOME is the /tmp volume.
RUN groupadd --gid 10001 pointseek && useradd --uid 10001 --gid 10001 --no-create-home --home-dir /tmp pointseek
USER 10001:10001
ENV HOME=/tmp
EXPOSE 7447
CMD ["supervise", "--help"]
