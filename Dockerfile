# Reviewer image: the pinned requirements (CPU torch) and the repository, run as a non-root user.
#   docker build -t dmap .
#   docker run --rm dmap            # prints the hopper σ=0.3 tables from the committed artifacts
# Train into the host's artifacts (README, "Docker"):
#   docker run --rm --user "$(id -u):$(id -g)" -v "$PWD/artifacts:/home/dmap/app/artifacts" dmap \
#     python dmap.py reproduce --envs hopper --sigmas 0.3 --seeds 0-2 --train --jobs 2
# The base is an exact Python patch release: the one the pins were made with (3.11.7).
FROM python:3.11.7-slim-bookworm

# PYTHONUNBUFFERED: Python's output is not held back behind PyBullet's C-level prints
# (its `argv[0]=` lines), so piped output keeps its order. MPLCONFIGDIR: writable for any --user.
ENV PYTHONUNBUFFERED=1 \
    PYTHONDONTWRITEBYTECODE=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    MPLCONFIGDIR=/tmp/matplotlib

RUN useradd --create-home --uid 1000 --user-group --shell /bin/bash dmap \
 && install -d -o dmap -g dmap /home/dmap/app
WORKDIR /home/dmap/app

# The install line is README's "Install" line, verbatim (CPU torch from the extra index,
# transitive pins from the lock). Installed as root into the image's Python; run as dmap.
COPY requirements.txt requirements-lock.txt ./
RUN pip install --extra-index-url https://download.pytorch.org/whl/cpu -r requirements.txt -c requirements-lock.txt

# The repository, artifacts included (see .dockerignore), owned by dmap so that reproduce can
# write artifacts/tables and train new cells.
COPY --chown=dmap:dmap . .
USER dmap

CMD ["python", "dmap.py", "reproduce", "--envs", "hopper", "--sigmas", "0.3", "--seeds", "0-2"]
