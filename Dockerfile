# The swarmloc image: agents, simhub, router and launcher all run from it.
FROM python:3.11-slim
WORKDIR /app
COPY pyproject.toml README.md ./
COPY agent ./agent
COPY simhub ./simhub
COPY protocol ./protocol
COPY swarmloc ./swarmloc
RUN pip install --no-cache-dir . && useradd --create-home swarm
USER swarm
# Rerun's usage analytics stay off in containers too.
ENV CI=true PYTHONUNBUFFERED=1
ENTRYPOINT ["swarmloc"]
