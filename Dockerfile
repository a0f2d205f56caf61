# CPU serving image: the embedded default model on 0.0.0.0, REST and KServe v2 on 8000, KServe v2
# gRPC on 8001, as a non-root user.
#
#   docker build -t drivemamba .
#   docker run --rm -p 8000:8000 -p 8001:8001 drivemamba
#   docker run --rm -p 8000:8000 -e DRIVEMAMBA_TOKEN=secret drivemamba    # any DRIVEMAMBA_* setting
#
# The install is `make serve`'s (tests/test_dockerfile.py keeps the two from drifting apart):
# torch and torchvision first, at the Makefile's versions (here from PyTorch's CPU index; the
# Makefile finds the same releases on this machine's wheel mirror), then the package with its
# server extra only, with numpy pinned as the project's environment pins it.

# -- the wheel of the package (the repository root is the package) ---------------------------
FROM python:3.11-slim AS build
WORKDIR /src
COPY . .
# files written with a private mode (0600) must stay readable by the non-root user once installed
RUN chmod -R a+rX . && pip wheel --no-deps --no-cache-dir --wheel-dir /wheels .

# -- the serving image -------------------------------------------------------------------------
FROM python:3.11-slim

ARG TORCH_VERSION=2.14.1
ARG TORCHVISION_VERSION=0.29.1
ARG NUMPY_VERSION=1.26.4

ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

# gcc: the native selective-scan kernel is compiled on first use for the processor it runs on
# (-march=native, into ~/.cache/drivemamba); without a compiler the server falls back to the
# plain-tensor scan, 25-40x slower on the scan (README, "The selective scan")
RUN apt-get update \
    && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*

RUN pip install --index-url https://download.pytorch.org/whl/cpu \
        "torch==${TORCH_VERSION}" "torchvision==${TORCHVISION_VERSION}"

COPY --from=build /wheels /wheels
# the wheel itself, then its server extra's requirements (pip takes the installed wheel for it)
RUN pip install --no-deps /wheels/drivemamba-*.whl \
    && pip install "drivemamba[server]" "numpy==${NUMPY_VERSION}" "ml_dtypes<0.6" \
    && rm -rf /wheels

RUN useradd --create-home --uid 10001 --shell /usr/sbin/nologin drivemamba
USER drivemamba
WORKDIR /home/drivemamba

# settings as DRIVEMAMBA_* variables (server/settings.py), so that `docker run -e` overrides them
ENV DRIVEMAMBA_HOST=0.0.0.0 \
    DRIVEMAMBA_PORT=8000 \
    DRIVEMAMBA_GRPC_PORT=8001
EXPOSE 8000 8001

# /healthz answers as soon as the process serves (the model loads behind /readyz); slim has no
# curl, so Python's urllib asks (a non-2xx answer or no answer raises: exit 1)
HEALTHCHECK --interval=30s --timeout=5s --start-period=60s --retries=3 \
    CMD ["python", "-c", "import os, urllib.request; urllib.request.urlopen('http://127.0.0.1:' + os.environ.get('DRIVEMAMBA_PORT', '8000') + '/healthz', timeout=4)"]

# no model source given: the embedded default model
CMD ["drivemamba", "serve"]
