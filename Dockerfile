# TIMR Studio: CPU image. Build: docker build -t timr .
# Run: docker run --rm -p 8000:8000 -e TIMR_TOKEN=change-me -v timr-data:/data timr
# (inside the container the server binds 0.0.0.0, which requires the API token)
# The image installs the wheel, as users do (`pip install timr_studio-<version>.whl`); the
# same wheel that .ci/run builds and checks (scripts/check_wheel.py).

# --- the wheel, built with the standard build frontend
FROM python:3.11-slim AS wheel
WORKDIR /src
COPY pyproject.toml README.md ./
COPY tracker_core ./tracker_core
COPY app ./app
RUN pip install --no-cache-dir build && python -m build --wheel --outdir /dist

# --- the runtime: the CPU torch build, then the wheel and its requirements
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
COPY --from=wheel /dist /tmp/dist
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir /tmp/dist/timr_studio-*.whl \
    && rm -rf /tmp/dist
WORKDIR /data
ENV TIMR_DATA_DIR=/data
EXPOSE 8000
ENTRYPOINT ["timr"]
CMD ["serve", "--host", "0.0.0.0", "--port", "8000"]
