# The planner service in a container: the same install path as `make` (a venv, pinned by constraints.txt, from this
# repo's files), serving on 0.0.0.0:8000.
#
#   docker build -t apivot .                                   # torch as pip resolves it (Linux: the CUDA build)
#   docker run --gpus all -p 8000:8000 apivot                  # GPU: needs the NVIDIA container toolkit on the host
#   docker run -p 8000:8000 -v /path/to/ckpt:/ckpt apivot --checkpoint /ckpt
#   docker build --build-arg TORCH_INDEX_URL=<PyTorch's CPU wheel index> -t apivot:cpu .   # smaller, CPU only
#
# Arguments after the image name replace the default --checkpoint (docs/api.md lists every flag).
FROM python:3.11-slim

ARG TORCH_INDEX_URL=
ENV PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PATH=/app/.venv/bin:$PATH

WORKDIR /app
RUN python -m venv /app/.venv

# torch first, in its own layer: it is most of the image and changes least. Same pin as everything else.
COPY constraints.txt ./
RUN pip install -c constraints.txt ${TORCH_INDEX_URL:+--index-url "$TORCH_INDEX_URL"} torch

COPY . .
RUN pip install -c constraints.txt -e ./client -e . \
    && useradd --create-home --uid 10001 apivot
# The server only reads /app, so it runs unprivileged without re-owning (and so duplicating) the installed layers.
USER apivot

EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/health', timeout=4)"]
ENTRYPOINT ["python", "-m", "server", "--host", "0.0.0.0", "--port", "8000"]
CMD ["--checkpoint", "checkpoints/apivot-tiny"]
