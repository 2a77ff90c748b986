# Multi-stage build: compile with the Rust toolchain, run on slim Debian as a non-root user.
# Builds what the README's first command builds (the service without the Stage 1 trainer, half
# the compile time); no Docker engine runs in CI, so keep the commands here the same as the
# README's. `--build-arg FEATURES=` builds every default feature (`train` jobs included).
FROM rust:1.95-slim-bookworm AS build
ARG FEATURES=--no-default-features
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY crates ./crates
# A workspace member: cargo reads its manifest even when it builds only the binary.
COPY python ./python
COPY benches ./benches
COPY configs ./configs
COPY migrations ./migrations
COPY static ./static
RUN cargo build --release --locked --bin cptrl $FEATURES

# onnxruntime's shared library from PyPI's wheel (no Python in the image), found through
# ORT_DYLIB_PATH: `--engine auto` runs on it the graphs the direct engine does not take, and
# `--engine ort` every model.
FROM python:3.11-slim-bookworm AS onnxruntime
RUN pip install --no-cache-dir --no-deps onnxruntime==1.32.0 \
 && cp /usr/local/lib/python3.11/site-packages/onnxruntime/capi/libonnxruntime.so.1.32.0 /libonnxruntime.so

FROM debian:bookworm-slim
COPY --from=onnxruntime /libonnxruntime.so /usr/local/lib/cptrl/libonnxruntime.so
RUN useradd --system --uid 10001 --home /var/lib/cptrl --create-home cptrl
COPY --from=build /src/target/release/cptrl /usr/local/bin/cptrl
COPY models /usr/share/cptrl/models
USER cptrl
WORKDIR /var/lib/cptrl
# A public address needs a token: run with `-e CPTRL_TOKEN=…` (the service refuses to start
# without one) and keep the database on a volume: `-v cptrl:/var/lib/cptrl`.
ENV CPTRL_ADDR=0.0.0.0:8080 CPTRL_MODELS=/usr/share/cptrl/models CPTRL_DB=/var/lib/cptrl/cptrl.db \
    ORT_DYLIB_PATH=/usr/local/lib/cptrl/libonnxruntime.so
VOLUME /var/lib/cptrl
EXPOSE 8080
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s CMD ["cptrl", "healthcheck"]
ENTRYPOINT ["cptrl"]
CMD ["serve"]
