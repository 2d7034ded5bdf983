# cofact-serve on a CUDA GPU. Build from the repository root:
#   docker build -f docker/server.Dockerfile -t cofactvla/server .
# Run it with a checkpoint, mounted and named explicitly (the image serves nothing without one):
#   docker run --gpus all -p 8000:8000 -p 50051:50051 -v /path/to/ckpt:/ckpt:ro -e COFACT_CKPT=/ckpt cofactvla/server
# COFACT_CKPT may also be a hub repo id (org/name[@revision]); mount a hub cache at /root/.cache/huggingface and
# pass HF_TOKEN for gated ones. HF_HUB_OFFLINE is the user's choice, not the image's.
FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1
RUN apt-get update && apt-get install -y --no-install-recommends python3.12 python3.12-venv curl \
    && rm -rf /var/lib/apt/lists/*
RUN python3.12 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /app
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY sim_clients ./sim_clients
COPY robot_client ./robot_client
COPY lab ./lab
COPY protos ./protos
RUN pip install ".[server]"

VOLUME ["/ckpt"]
EXPOSE 8000 50051
# /readyz, not /healthz: a server still loading or warming its model answers 503 and is not healthy yet.
HEALTHCHECK --interval=10s --timeout=3s --start-period=600s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
# --require-ckpt: without COFACT_CKPT (or --ckpt) the container exits with a one-line message, never serving
# the bundled random tiny model by accident.
ENTRYPOINT ["cofact-serve", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "50051", "--require-ckpt"]
CMD []
