# The LIVE-RIS services, for arm64 (Raspberry Pi 4B) and amd64:
#   docker buildx build --platform linux/arm64,linux/amd64 -t live-ris:latest .
# Every dependency has wheels for both (eclipse-zenoh, numpy, pymavlink builds from source).
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends gcc libc6-dev \
    && rm -rf /var/lib/apt/lists/*
WORKDIR /app
COPY pyproject.toml README.md ./
COPY liveris liveris
COPY schemas schemas
COPY services services
RUN pip install --no-cache-dir . && useradd -r -G dialout liveris
USER liveris
ENTRYPOINT []
CMD ["liveris", "--help"]
