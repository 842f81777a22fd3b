# grasp-server image: built with the Rust toolchain, run from distroless as a non-root user.
#
#   docker build -t grasp-server .
#   docker run --rm -p 50051:50051 -p 9090:9090 grasp-server
#
# Configuration is the server's own: flags after the image name, or GRASP_* variables
# (`docker run --rm grasp-server --help` lists them).

FROM rust:1-bookworm AS build
WORKDIR /src
COPY . .
RUN cargo build --release -p grasp-server --locked \
 && install -D -m 0755 target/release/grasp-server /out/usr/local/bin/grasp-server \
 && mkdir -p /out/etc/grasp/grippers /out/etc/grasp/models \
 && cp models/*.onnx /out/etc/grasp/models/

# distroless/cc carries glibc and libgcc_s, all the binary links against; debian12 matches
# the bookworm build stage.
FROM gcr.io/distroless/cc-debian12:nonroot
COPY --from=build /out/ /
# Numeric, so that Kubernetes' runAsNonRoot can verify it.
USER 65532:65532
# Extra gripper TOML files, added to the built-in catalogue. The directory exists in the
# image (empty), so the variable is safe without a volume.
ENV GRASP_GRIPPERS_DIR=/etc/grasp/grippers
# Learned-explorer models, GRIPPER.onnx each; the shipped ones are in the image, and a volume
# mounted here replaces them (a file replaced in it is picked up without a restart).
ENV GRASP_MODELS_DIR=/etc/grasp/models
VOLUME ["/etc/grasp/grippers", "/etc/grasp/models"]
# gRPC (planner, health, reflection) and admin HTTP (/metrics, /live, /ready).
EXPOSE 50051 9090
ENTRYPOINT ["/usr/local/bin/grasp-server"]
