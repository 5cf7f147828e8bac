# Reviewer image: the pinned requirements (CPU torch) and the repository, run as a non-root user.
#   docker build -t dmap .
#   docker run --rm dmap            # the σ=0.3 tables of all four bodies and the scorecard against the paper
# Train into the host's artifacts (README, "Docker"):
#   docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/artifacts:/home/dmap/app/artifacts" dmap \
#     python dmap.py reproduce --envs hopper --sigmas 0.3 --seeds 0-2 --train --jobs 2
# The base is an exact Python patch release, the one the pins were made with (3.11.7).
FROM python:3.11.7-slim-bookworm

# PYTHONUNBUFFERED: Python's output is not held back behind PyBullet's C-level prints
# (its `argv[0]=` lines), so piped output keeps its order. MPLCONFIGDIR: writable for any --user.
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/tmp/matplotlib

RUN groupadd --gid 1000 dmap \
 && useradd --create-home --uid 1000 --gid 1000 --shell /bin/bash dmap \
 && install -d -o dmap -g dmap /home/dmap/app
WORKDIR /home/dmap/app

# pybullet 3.2.7 has a wheel for x86_64 only: elsewhere (arm64) pip builds it and needs g++.
# hadolint ignore=DL3008
RUN if [ "$(dpkg --print-architecture)" != amd64 ]; then \
      apt-get update && apt-get install -y --no-install-recommends g++ && rm -rf /var/lib/apt/lists/*; \
    fi

# README's "Install" line, verbatim: CPU torch from the extra index, transitive pins from the
# lock. Installed as root into the image's Python; the image runs as dmap.
COPY requirements.txt requirements-lock.txt ./
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.txt -c requirements-lock.txt
# Where the CPU index cannot be reached, pip falls back to PyPI, whose torch for Linux x86_64 is
# the multi-GB CUDA build: stop the build there, in one clear line.
RUN python -c "import sys, torch; torch.version.cuda is None or sys.exit(f'torch {torch.__version__} is a CUDA build (CUDA {torch.version.cuda}): the CPU wheel index was not reached; see the README, Install')"

# The repository, committed artifacts included (see .dockerignore), owned by dmap so that
# reproduce --train can add cells; then run as dmap (uid 1000). The default command writes its
# table files to /tmp/tables, so it needs no write access to the tree.
COPY --chown=dmap:dmap . .
USER 1000:1000

CMD ["python", "dmap.py", "reproduce", "--envs", "ant,half_cheetah,walker,hopper", "--sigmas", "0.3", "--seeds", "0-2", \
     "--compare-paper", "--out", "/tmp/tables"]
