# cofact-serve on a CUDA GPU. Build from the repository root:
#   docker build -f docker/server.Dockerfile -t cofactvla/server .
FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 HF_HUB_OFFLINE=1 PYTHONUNBUFFERED=1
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
COPY protos ./protos
RUN pip install ".[server]"

# Checkpoints are mounted here (docker run -v /path/to/ckpt:/ckpt); without one the bundled tiny checkpoint is served.
VOLUME ["/ckpt"]
EXPOSE 8000 50051
HEALTHCHECK --interval=10s --timeout=3s --start-period=120s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8000/healthz || exit 1
ENTRYPOINT ["cofact-serve", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "50051"]
CMD []
