# The image the Job runs: occ and its stage binaries, and the shipped graph files.
# docker build -f deploy/k8s/Dockerfile -t occ:0.1.0 .
FROM rust:1.95-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --bins

FROM debian:bookworm-slim
COPY --from=build /src/target/release/occ /src/target/release/occ-ingest \
    /src/target/release/occ-voxelizer /src/target/release/occ-forecaster \
    /src/target/release/occ-critic /src/target/release/occ-scorer \
    /src/target/release/occ-recorder /usr/local/bin/
COPY deploy /opt/occ/deploy
ENTRYPOINT []
