# tanklab: one image for every part of the virtual lab (see docker-compose.yml).
FROM python:3.11-slim

# CPU-only torch: the default wheel on PyPI for Linux is a multi-GB CUDA build.
ARG TORCH_INDEX_URL=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1

RUN useradd --create-home --uid 10001 lab \
 && mkdir /data && chown lab:lab /data
WORKDIR /app
COPY pyproject.toml README.md ./
COPY src ./src
RUN pip install --index-url "$TORCH_INDEX_URL" "torch>=2.4" \
 && pip install .

USER lab
VOLUME ["/data"]
CMD ["tanklab", "--help"]
