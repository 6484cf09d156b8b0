# The paper's 1024x320 run: a coordinator and 4 GPU workers (an Indexed Job).
#
#   kubectl create secret generic monodist-token --from-literal=token=$(head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n')
#   kubectl apply -f deploy/kubernetes.yaml
#
# Expects the image monodist:cuda (deploy/Dockerfile with FEATURES=cuda) and two claims:
# `kitti` (the KITTI raw root, read by every pod) and `monodist-runs` (checkpoints, metrics).
# The encoders start from torchvision's ImageNet ResNet18, read by every pod from the `kitti`
# claim: put https://download.pytorch.org/models/resnet18-f37072fd.pth in its root.
# A failure restarts the pods (up to backoffLimit times): the coordinator resumes from its
# newest checkpoint that verifies when the run folder has one, and the workers register
# with it again, so the run continues as if never stopped (the epoch in flight retrained).
apiVersion: v1
kind: Service
metadata:
  name: monodist-coordinator
spec:
  selector:
    app: monodist-coordinator
  ports:
    - name: grpc
      port: 50051
---
apiVersion: batch/v1
kind: Job
metadata:
  name: monodist-coordinator
spec:
  backoffLimit: 3
  template:
    metadata:
      labels:
        app: monodist-coordinator
    spec:
      restartPolicy: OnFailure
      containers:
        - name: coordinator
          image: monodist:cuda
          command: ["sh", "-c"]
          # A fresh run, or the resumption of the one in /runs (its configuration comes from
          # the checkpoint).
          args:
            - |
              out=/runs/paper-1024x320
              if ls -d "$out"/checkpoints/epoch-* >/dev/null 2>&1; then
                run="--resume"
              else
                run="--preset=paper-1024x320-4gpu --pretrained=/data/resnet18-f37072fd.pth
                  --data=/data --split=/data/splits/eigen_zhou/train_files.txt"
              fi
              exec coordinator $run --out="$out" --listen=0.0.0.0:50051 \
                --token-file=/secrets/token
          ports:
            - containerPort: 50051
          volumeMounts:
            - { name: kitti, mountPath: /data, readOnly: true }
            - { name: runs, mountPath: /runs }
            - { name: token, mountPath: /secrets, readOnly: true }
          resources:
            requests: { cpu: "2", memory: 8Gi }
      volumes:
        - name: kitti
          persistentVolumeClaim: { claimName: kitti, readOnly: true }
        - name: runs
          persistentVolumeClaim: { claimName: monodist-runs }
        - name: token
          secret: { secretName: monodist-token }
---
apiVersion: batch/v1
kind: Job
metadata:
  name: monodist-workers
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimit: 12
  template:
    spec:
      # A worker exits when the run stops; restarted, it registers with the resumed
      # coordinator.
      restartPolicy: OnFailure
      containers:
        - name: worker
          image: monodist:cuda
          args:
            - worker
            - --coordinator=http://monodist-coordinator:50051
            - --backend=cuda
            - --listen=0.0.0.0:50052
            - --token-file=/secrets/token
          env:
            # Peers dial each other by pod IP.
            - name: POD_IP
              valueFrom:
                fieldRef: { fieldPath: status.podIP }
            - name: MONODIST_ADVERTISE
              value: $(POD_IP):50052
          ports:
            - containerPort: 50052
          volumeMounts:
            - { name: kitti, mountPath: /data, readOnly: true }
            - { name: token, mountPath: /secrets, readOnly: true }
          resources:
            limits: { nvidia.com/gpu: 1 }
            requests: { cpu: "8", memory: 32Gi }
      volumes:
        - name: kitti
          persistentVolumeClaim: { claimName: kitti, readOnly: true }
        - name: token
          secret: { secretName: monodist-token }
