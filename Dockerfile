# One image for the API, the workers and the prestart migration (see docker-compose.yml).
FROM python:3.11-slim

# open3d needs libgomp and libusb at import time; libgl for its rendering module.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 libusb-1.0-0 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    TUBEWATCH_DATA_DIR=/data

WORKDIR /app
COPY pyproject.toml README.md alembic.ini ./
COPY tubewatch ./tubewatch
COPY backend ./backend
COPY worker ./worker
COPY frontend ./frontend
COPY migrations ./migrations
RUN pip install .

RUN useradd --system --uid 10001 --home-dir /app tubewatch \
 && mkdir -p /data && chown tubewatch /data
USER tubewatch
VOLUME ["/data"]
EXPOSE 8000

CMD ["python", "-m", "backend.cli", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0", "--no-migrate"]
