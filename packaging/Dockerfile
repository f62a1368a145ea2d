# Headless server image: ingest, label, train, query and EGL rendering (no X server needed).
#   docker build -f packaging/Dockerfile -t ovaf .
#   docker run --rm -v "$PWD/out:/app/out" ovaf demo --out out
FROM python:3.11-slim-bookworm
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 EGL_PLATFORM=surfaceless HF_HUB_OFFLINE=1 \
    TOKENIZERS_PARALLELISM=false OVAF_HOME=/app
WORKDIR /app
COPY packaging/apt-packages.txt packaging/install-system-deps.sh packaging/
RUN apt-get update -qq && apt-get install -y -qq --no-install-recommends make \
 && bash packaging/install-system-deps.sh && rm -rf /var/lib/apt/lists/*
# A bare `torch` pulls the multi-GB CUDA build: pass the PyTorch CPU wheel index as TORCH_INDEX_URL at build time.
ARG TORCH_INDEX_URL=""
RUN pip install ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch==2.13.0
COPY . .
RUN pip install -c packaging/constraints.txt -e "."
ENTRYPOINT ["python", "app.py"]
CMD ["--help"]
