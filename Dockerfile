# The LIVE-RIS services, for arm64 (Raspberry Pi 4B) and amd64:
#   docker buildx build --platform linux/arm64,linux/amd64 -t live-ris:latest .
# Every dependency has wheels for both (eclipse-zenoh, numpy, pymavlink builds from source).
# EXTRAS: pyproject.toml's extras to install too. The Pi's image has none: what its
# services run and no more, no plotting, no viewer (docs/deployment.md, "What each
# install holds"); compose.yaml builds the laptop's view with EXTRAS=view:
#   docker buildx build --build-arg EXTRAS=view -t live-ris-view:latest .
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY liveris liveris
COPY schemas schemas
COPY services services
# dialout owns serial devices on Debian and Raspberry Pi OS (gid 20): mav-ingest and the
# ris-driver open theirs as this user (compose.yaml adds the host's group, in case it
# differs). The recorder runs as the owner of its data folder instead (compose.yaml).
# Declared here, not above: every RUN after an ARG depends on it, and the images with
# other EXTRAS then share the layers up to this one.
ARG EXTRAS=""
RUN pip install --no-cache-dir ".${EXTRAS:+[$EXTRAS]}" && useradd -r -G dialout liveris
USER liveris
ENTRYPOINT []
CMD ["liveris", "--help"]
