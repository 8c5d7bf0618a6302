# syntax=docker/dockerfile:1
# meshtex: one image for the API and the GPU workers (`meshtex serve`, `meshtex worker`).
#   CPU torch (default):  docker build -f docker/Dockerfile -t meshtex .
#   CUDA torch (workers): docker build -f docker/Dockerfile --build-arg TORCH_INDEX=https://pypi.org/simple -t meshtex:cuda .
# Dependencies, torch first in its own layer, are installed before the code is copied, so a code
# change rebuilds only the last layers.

ARG PYTHON_IMAGE=python:3.11-slim-bookworm

FROM ${PYTHON_IMAGE} AS base
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PYTHONUNBUFFERED=1 \
    NVIDIA_VISIBLE_DEVICES=all \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
# headless EGL through libglvnd: Mesa's llvmpipe on CPU hosts, the driver's libEGL_nvidia (mounted by
# the NVIDIA container runtime) on GPU hosts, which the vendor file below makes libglvnd pick
# hadolint ignore=DL3008
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgl1 libegl1 libglvnd0 libegl-mesa0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/* \
 && mkdir -p /usr/share/glvnd/egl_vendor.d \
 && printf '{"file_format_version": "1.0.0", "ICD": {"library_path": "libEGL_nvidia.so.0"}}\n' \
    > /usr/share/glvnd/egl_vendor.d/10_nvidia.json

FROM base AS deps
ARG TORCH_VERSION=2.13.0
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
RUN python -m venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH
RUN pip install --index-url "${TORCH_INDEX}" --extra-index-url https://pypi.org/simple "torch==${TORCH_VERSION}"
COPY pyproject.toml /tmp/pyproject.toml
# the project's dependencies alone (read from pyproject.toml), so this layer outlives code changes
RUN python -c "import tomllib; print('\n'.join(tomllib.load(open('/tmp/pyproject.toml', 'rb'))['project']['dependencies']))" \
    > /tmp/requirements.txt \
 && pip install -r /tmp/requirements.txt

FROM base AS runtime
COPY --from=deps /opt/venv /opt/venv
ENV PATH=/opt/venv/bin:$PATH \
    HOME=/home/meshtex \
    HF_HUB_OFFLINE=1
RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin meshtex
WORKDIR /app
COPY pyproject.toml README.md ./
COPY engine ./engine
COPY service ./service
COPY worker ./worker
COPY cli ./cli
RUN pip install --no-deps . \
 && rm -rf /app/build
USER 10001
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s --start-period=30s --retries=3 \
    CMD ["python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz', timeout=4)"]
ENTRYPOINT ["meshtex"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
