# monodist: the coordinator, the worker and the monodist tool in one image.
#
#   docker build -f deploy/Dockerfile -t monodist:cpu .
#   docker build -f deploy/Dockerfile -t monodist:cuda \
#       --build-arg FEATURES=cuda --build-arg RUNTIME=nvidia/cuda:12.6.3-runtime-ubuntu24.04 .
#
# (Run from the repository root.) FEATURES picks the worker's backends (cpu, cuda, wgpu).

ARG RUNTIME=debian:trixie-slim

FROM rust:1.92-trixie AS build
ARG FEATURES=cpu
WORKDIR /src
COPY . .
RUN cargo build --release -p coordinator -p monodist --bin coordinator --bin monodist \
 && cargo build --release -p worker --no-default-features --features "$FEATURES" \
 && mkdir /out && cp target/release/coordinator target/release/worker target/release/monodist /out/

FROM ${RUNTIME}
RUN useradd --create-home --uid 1000 monodist
COPY --from=build /out/ /usr/local/bin/
USER monodist
WORKDIR /home/monodist
# 50051: the coordinator's service; 50052: a worker's ring (Peer) service.
EXPOSE 50051 50052
CMD ["coordinator", "--help"]
