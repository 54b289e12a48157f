# TIMR Studio: CPU image. Build: docker build -t timr . ; run: docker run --rm timr
FROM python:3.11-slim
WORKDIR /opt/timr
RUN apt-get update && apt-get install -y --no-install-recommends libgl1 libglib2.0-0 \
    && rm -rf /var/lib/apt/lists/*
COPY pyproject.toml README.md ./
COPY tracker_core ./tracker_core
COPY app ./app
COPY static ./static
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
    && pip install --no-cache-dir .
ENTRYPOINT ["timr"]
CMD ["track", "demo", "--out", "/tmp/demo"]
