# One image for the API, the workers, the viewer and the prestart migration (see docker-compose.yml).
# The package is installed as a wheel with the pinned versions of requirements.lock (regenerate:
# scripts/lock.sh); the image runs from an empty working directory, not from the source tree.
FROM python:3.11-slim AS build
WORKDIR /src
COPY pyproject.toml README.md ./
COPY tubewatch ./tubewatch
COPY apps ./apps
COPY backend ./backend
COPY worker ./worker
COPY frontend ./frontend
COPY migrations ./migrations
RUN pip wheel --no-deps --wheel-dir /wheels .

FROM python:3.11-slim

# open3d needs libgomp and libusb at import time; libgl for its rendering module.
RUN apt-get update \
 && apt-get install -y --no-install-recommends libgomp1 libusb-1.0-0 libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/*

ENV PYTHONDONTWRITEBYTECODE=1 PYTHONUNBUFFERED=1 PIP_NO_CACHE_DIR=1 \
    TUBEWATCH_DATA_DIR=/data

COPY requirements.lock /tmp/requirements.lock
RUN pip install --no-deps -r /tmp/requirements.lock
COPY --from=build /wheels /wheels
RUN pip install --no-deps /wheels/*.whl && pip check && rm -rf /wheels

RUN useradd --system --uid 10001 --home-dir /srv/tubewatch --create-home tubewatch \
 && mkdir -p /data && chown tubewatch /data
USER tubewatch
WORKDIR /srv/tubewatch
VOLUME ["/data"]
EXPOSE 8000 8080

CMD ["tubewatch", "serve", "--host", "0.0.0.0", "--port", "8000", "--workers", "0", "--no-viewer", "--no-migrate"]
