# meshtex worker/service image. GPU hosts: run with the NVIDIA container runtime so that the driver's EGL
# is mounted (NVIDIA_DRIVER_CAPABILITIES must include graphics). CPU hosts use Mesa llvmpipe.
FROM python:3.11-slim-bookworm
ENV DEBIAN_FRONTEND=noninteractive \
    PIP_NO_CACHE_DIR=1 \
    NVIDIA_DRIVER_CAPABILITIES=compute,utility,graphics
RUN apt-get update \
 && apt-get install -y --no-install-recommends libegl1 libegl-mesa0 libgl1-mesa-dri \
 && rm -rf /var/lib/apt/lists/*
WORKDIR /app
ARG TORCH_SPEC="torch==2.13.0"
COPY pyproject.toml README.md ./
COPY engine ./engine
COPY service ./service
COPY worker ./worker
RUN pip install "${TORCH_SPEC}" && pip install .
ENTRYPOINT ["meshtex"]
CMD ["demo", "--out", "/data/demo"]
