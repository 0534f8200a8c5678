# probebake service image: the same install steps as the README, plus Mesa's EGL (llvmpipe).
# One image for the API (`probebake serve`) and the bake workers (`probebake worker`): with
# PROBEBAKE_BROKER_URL set a worker is a Celery worker (docker-compose.yml, docs/FARM.md).
# For an NVIDIA GPU run with the NVIDIA container toolkit (--gpus all, NVIDIA_DRIVER_CAPABILITIES
# including graphics); EGL then picks the NVIDIA vendor library (10_nvidia.json) and the same code
# runs on the GPU.
FROM python:3.11-slim-bookworm

RUN apt-get update \
 && DEBIAN_FRONTEND=noninteractive apt-get install -y --no-install-recommends \
      libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libglvnd0 make nodejs npm \
 && rm -rf /var/lib/apt/lists/*

WORKDIR /app
COPY pyproject.toml README.md ./
COPY renderer renderer
COPY shaders shaders
COPY service service
COPY package.json package-lock.json ./
# the page's pinned npm packages, vendored into service/static/vendor (make setup does the same)
RUN npm ci --ignore-scripts --no-audit --no-fund --loglevel=error \
 && python -m service.webassets && rm -rf node_modules
RUN pip install --no-cache-dir ".[farm]"

ENV PROBEBAKE_DATA=/data
VOLUME /data
EXPOSE 8000
HEALTHCHECK --interval=30s --timeout=5s CMD python -c "import urllib.request; urllib.request.urlopen('http://127.0.0.1:8000/healthz')"
CMD ["probebake", "serve", "--host", "0.0.0.0", "--port", "8000", "--data", "/data"]
