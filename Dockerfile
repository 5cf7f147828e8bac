# Reviewer image: the pinned requirements (CPU torch) and the repository.
#   docker build -t dmap .
#   docker run --rm dmap python dmap.py reproduce
FROM python:3.11-slim
WORKDIR /dmap
COPY requirements.txt .
# torch from the CPU wheel index first, so the pin below finds it installed (no CUDA download)
RUN pip install --no-cache-dir torch==2.13.0 --index-url https://download.pytorch.org/whl/cpu \
 && pip install --no-cache-dir -r requirements.txt
COPY . .
CMD ["python", "dmap.py", "--help"]
