# One GPU server and N LIBERO clients against it (N = WORKERS environment processes, each its own
# connection, sharing one resumable episode log):
#   CKPT_DIR=/path/to/ckpt WORKERS=4 docker compose -f docker/compose.yaml up
# (CKPT_DIR is required: the server image refuses to start without a checkpoint.)
services:
  server:
    build:
      context: ..
      dockerfile: docker/server.Dockerfile
    command: ["--max-batch", "16", "--max-wait-ms", "5"]
    volumes:
      - ${CKPT_DIR:?set CKPT_DIR to a pi0.5 checkpoint directory}:/ckpt:ro
    ports:
      - "8000:8000"
      - "50051:50051"
    environment:
      COFACT_API_KEY:  # passed on only when set: cofact-serve refuses an empty key (it would serve without one)
      COFACT_CKPT: /ckpt
    deploy:
      resources:
        reservations:
          devices:
            - driver: nvidia
              count: 1
              capabilities: [gpu]
    healthcheck:
      # ready = loaded and warmed (a full-size model takes minutes); the clients start only then
      test: ["CMD", "curl", "-fsS", "http://127.0.0.1:8000/readyz"]
      interval: 10s
      timeout: 3s
      start_period: 600s
      retries: 3

  libero:
    build:
      context: ..
      dockerfile: docker/client.Dockerfile
    command: ["libero", "--suite", "${SUITE:-goal}", "--host", "server", "--port", "8000",
              "--episodes", "${EPISODES:-50}", "--workers", "${WORKERS:-4}", "--out", "/out"]
    volumes:
      - ${OUT_DIR:-./out}:/out
    depends_on:
      server:
        condition: service_healthy
