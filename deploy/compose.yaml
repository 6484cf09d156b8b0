# A coordinator and two CPU workers on one Docker host.
#
#   docker build -f deploy/Dockerfile -t monodist:cpu .
#   head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n' > deploy/token.txt
#   KITTI=/path/to/kitti_raw docker compose -f deploy/compose.yaml up
#
# The encoders start from torchvision's ImageNet ResNet18, which every container reads from
# the KITTI root: download it there first
# (curl -o $KITTI/resnet18-f37072fd.pth https://download.pytorch.org/models/resnet18-f37072fd.pth).
#
# The run folder (checkpoints, metrics.jsonl) lands in the `runs` volume; rerun with
# `--resume` appended to the coordinator's command to continue it.

x-worker: &worker
  image: monodist:cpu
  depends_on: [coordinator]
  secrets: [token]
  volumes:
    - ${KITTI:?set KITTI to the KITTI raw root}:/data:ro
  environment:
    MONODIST_COORDINATOR: http://coordinator:50051

services:
  coordinator:
    image: monodist:cpu
    secrets: [token]
    volumes:
      - ${KITTI}:/data:ro
      - runs:/runs
    command:
      - coordinator
      - --workers=2
      - --data=/data
      - --split=/data/splits/eigen_zhou/train_files.txt
      - --preset=paper-640x192
      - --pretrained=/data/resnet18-f37072fd.pth
      - --batch-size=6
      - --out=/runs/compose
      - --listen=0.0.0.0:50051
      - --token-file=/run/secrets/token

  worker-0:
    <<: *worker
    command: [worker, --backend=cpu, --listen=0.0.0.0:50052, --advertise=worker-0:50052, --token-file=/run/secrets/token]

  worker-1:
    <<: *worker
    command: [worker, --backend=cpu, --listen=0.0.0.0:50052, --advertise=worker-1:50052, --token-file=/run/secrets/token]

secrets:
  token:
    file: ./token.txt

volumes:
  runs:
