# The image the generated compose files run (deploy/hosts/<host>/compose.yaml): mavswarm and its
# dependencies; the host folder with configs and certificates is mounted at run time, never baked in.
FROM python:3.11-slim
WORKDIR /opt/mavswarm
COPY pyproject.toml README.md ./
COPY mavswarm mavswarm
COPY wire wire
COPY agent agent
COPY world world
COPY recorder recorder
COPY deploy deploy
COPY vehicle vehicle
RUN pip install --no-cache-dir . && python -c "from deploy.launcher import warm_up_kernels; warm_up_kernels()"
ENTRYPOINT ["mavswarm"]
