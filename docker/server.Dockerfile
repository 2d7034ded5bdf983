# cofact-serve on a CUDA GPU. Build from the repository root:
#   docker build -f docker/server.Dockerfile -t cofactvla/server .
# Run it with a checkpoint, mounted and named explicitly (the image serves nothing without one):
#   docker run --gpus all -p 8000:8000 -p 50051:50051 -v /path/to/ckpt:/ckpt:ro -e COFACT_CKPT=/ckpt cofactvla/server
# COFACT_CKPT may also be a hub repo id (org/name[@revision]); mount a hub cache at /root/.cache/huggingface and
# pass HF_TOKEN for gated ones. HF_HUB_OFFLINE is the user's choice, not the image's.
#
# The NVIDIA driver: the image carries no CUDA of its own; torch's wheels bring theirs, and the host's driver
# must run it (docker/README.md). By default the image holds torch 2.11.0's CUDA 12.6 build, which runs on
# driver 525.60.13 or newer (Ampere, Ada, Hopper). For the driver of the machine that will run it:
#   docker build --build-arg CUDA_DRIVER=$(nvidia-smi --query-gpu=driver_version --format=csv,noheader) ...
# gives the CUDA 12.8 build for drivers 570-579 (needed for Blackwell) and the package index's CUDA 13.0 build for
# 580 or newer (server/cofact_server/cuda_build.py chooses). With too old a driver, cofact-serve --device cuda
# exits with one line naming the driver, torch's CUDA version and CUDA's own message.
FROM ubuntu:24.04

ARG CUDA_DRIVER=550.0
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    NVIDIA_VISIBLE_DEVICES=all NVIDIA_DRIVER_CAPABILITIES=compute,utility
# build-essential and python3.12-dev: Triton compiles a small C launcher on --compile's first call
RUN apt-get update && apt-get install -y --no-install-recommends python3.12 python3.12-venv python3.12-dev \
    build-essential curl \
    && rm -rf /var/lib/apt/lists/*
RUN python3.12 -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH

WORKDIR /app
COPY server/cofact_server/cuda_build.py ./cuda_build.py
# torch first, from the index the driver needs (nothing extra for 580+), so the install below finds it satisfied
RUN torch_args=$(python cuda_build.py --driver "$CUDA_DRIVER") \
    && if [ -n "$torch_args" ]; then pip install $torch_args; fi
COPY pyproject.toml README.md ./
COPY server ./server
COPY client ./client
COPY sim_clients ./sim_clients
COPY robot_client ./robot_client
COPY lab ./lab
COPY protos ./protos
# the thin client and the simulators are distributions of their own; the project finds them here by name
RUN pip install ./client ./sim_clients ".[server]"

VOLUME ["/ckpt"]
EXPOSE 8000 50051
# /readyz, not /healthz: a server still loading or warming its model answers 503 and is not healthy yet.
HEALTHCHECK --interval=10s --timeout=3s --start-period=600s --retries=3 \
    CMD curl -fsS http://127.0.0.1:8000/readyz || exit 1
# --require-ckpt: without COFACT_CKPT (or --ckpt) the container exits with a one-line message, never serving
# the bundled random tiny model by accident.
ENTRYPOINT ["cofact-serve", "--host", "0.0.0.0", "--port", "8000", "--grpc-port", "50051", "--require-ckpt"]
CMD []
