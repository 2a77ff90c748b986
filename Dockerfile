# Multi-stage build: compile with the Rust toolchain, run on slim Debian as a non-root user.
# Mirrors what CI builds (`cargo build --release`); no Docker engine runs in CI, so keep the
# commands here the same as the README's.
FROM rust:1.95-slim-bookworm AS build
WORKDIR /src
COPY Cargo.toml Cargo.lock ./
COPY src ./src
COPY benches ./benches
RUN cargo build --release --locked --bin cptrl

FROM debian:bookworm-slim
RUN useradd --system --uid 10001 --home /var/lib/cptrl --create-home cptrl
COPY --from=build /src/target/release/cptrl /usr/local/bin/cptrl
USER cptrl
WORKDIR /var/lib/cptrl
ENTRYPOINT ["cptrl"]
CMD ["sim", "run", "--seed", "1", "--peds", "10"]
