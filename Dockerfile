# ContextFlow GPU inference server: `docker build -t contextflow-serve .`
#   docker run --gpus all -p 8000:8000 -v $PWD/ckpt:/ckpt:ro -e CONTEXTFLOW_AUTH_TOKEN=... \
#       contextflow-serve --ckpt /ckpt [--default-demo /ckpt/demo.npz] [--max-sessions N] [--cache-bytes N]
# torch's CUDA wheels carry their own CUDA libraries; the base image brings the driver-facing runtime.
FROM nvidia/cuda:12.6.3-runtime-ubuntu24.04

ENV DEBIAN_FRONTEND=noninteractive PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH
RUN apt-get update \
    && apt-get install -y --no-install-recommends python3 python3-venv \
    && rm -rf /var/lib/apt/lists/* \
    && python3 -m venv $VIRTUAL_ENV

WORKDIR /app
# Dependencies first (cached layer), then the source. torch: the CUDA build from PyTorch's index (the Makefile
# pins the CPU build for CPU machines; constraints.txt leaves torch out, since its build depends on the machine).
# Everything else at the versions `make install` uses: constraints.txt, the last green CI run.
RUN pip install --index-url https://download.pytorch.org/whl/cu126 "torch>=2.4"
COPY constraints.txt pyproject.toml README.md ./
COPY protocol protocol
COPY client client
COPY model model
COPY server server
COPY datasets datasets
COPY train train
COPY sim_clients sim_clients
RUN pip install -c constraints.txt ".[server]"

# Sessions are soft state: run as many replicas as you like behind a load balancer (docs/DEPLOY.md).
EXPOSE 8000
RUN useradd --create-home contextflow
USER contextflow
HEALTHCHECK --interval=15s --timeout=5s --start-period=120s --retries=3 \
    CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"
ENTRYPOINT ["contextflow-serve", "--host", "0.0.0.0", "--port", "8000", "--device", "auto"]
