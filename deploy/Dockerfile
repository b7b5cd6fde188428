# One image with both binaries. Build: docker build -f deploy/Dockerfile -t cacti .
FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release --workspace --bins

FROM debian:bookworm-slim
RUN apt-get update && apt-get install -y --no-install-recommends ca-certificates mesa-vulkan-drivers && rm -rf /var/lib/apt/lists/*
COPY --from=build /src/target/release/coordinator /src/target/release/worker /usr/local/bin/
COPY deploy/campaigns /opt/cacti/campaigns
EXPOSE 7070
ENTRYPOINT ["/usr/local/bin/coordinator"]
CMD ["serve", "--listen", "0.0.0.0:7070", "--db", "/data/cacti.db", "--artifacts", "file:///data/artifacts"]
