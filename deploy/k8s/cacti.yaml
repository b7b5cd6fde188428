# The coordinator as a single-replica StatefulSet (SQLite on a persistent volume) and workers as a Deployment.
# The token lives in a Secret: kubectl create secret generic cacti-token --from-literal=token=$(openssl rand -hex 32)
# Artifacts: set --artifacts to an s3:// URL so workers on any node can read them; the coordinator and workers take
# the AWS_* variables from the Secret cacti-s3 when there is one (optional: node or pod roles work without it):
#   kubectl create secret generic cacti-s3 --from-literal=AWS_ACCESS_KEY_ID=... --from-literal=AWS_SECRET_ACCESS_KEY=... \
#     --from-literal=AWS_REGION=... [--from-literal=AWS_ENDPOINT=https://... for a non-AWS S3 API]
# Check with: bash deploy/k8s/validate.sh (schemas of Kubernetes 1.30, strict).
apiVersion: v1
kind: Service
metadata: { name: cacti-coordinator }
spec:
  selector: { app: cacti-coordinator }
  ports: [{ name: grpc, port: 7070, targetPort: 7070 }]
---
apiVersion: apps/v1
kind: StatefulSet
metadata: { name: cacti-coordinator }
spec:
  serviceName: cacti-coordinator
  replicas: 1
  selector: { matchLabels: { app: cacti-coordinator } }
  template:
    metadata: { labels: { app: cacti-coordinator } }
    spec:
      containers:
        - name: coordinator
          image: cacti-coordinator:latest   # bash deploy/docker/build-images.sh, then push to your registry
          args: ["serve", "--listen", "0.0.0.0:7070", "--db", "/data/cacti.db", "--artifacts", "s3://my-bucket/cacti",
                 "--metrics-listen", "0.0.0.0:9464"]
          env:
            - name: CACTI_TOKEN
              valueFrom: { secretKeyRef: { name: cacti-token, key: token } }
          envFrom: [{ secretRef: { name: cacti-s3, optional: true } }]
          ports: [{ containerPort: 7070, name: grpc }, { containerPort: 9464, name: metrics }]
          volumeMounts: [{ name: data, mountPath: /data }]
          readinessProbe:
            grpc: { port: 7070 }          # grpc.health.v1, served without the token
            periodSeconds: 5
  volumeClaimTemplates:
    - metadata: { name: data }
      spec: { accessModes: ["ReadWriteOnce"], resources: { requests: { storage: 20Gi } } }
---
apiVersion: apps/v1
kind: Deployment
metadata: { name: cacti-worker }
spec:
  replicas: 4
  selector: { matchLabels: { app: cacti-worker } }
  template:
    metadata: { labels: { app: cacti-worker } }
    spec:
      terminationGracePeriodSeconds: 60   # SIGTERM: the worker stops leasing, finishes or gives back its jobs
      containers:
        - name: worker
          image: cacti-worker:latest
          args: ["--coordinator", "http://cacti-coordinator:7070", "--slots", "8", "--drain-timeout-s", "45"]
          env:
            - name: CACTI_TOKEN
              valueFrom: { secretKeyRef: { name: cacti-token, key: token } }
          envFrom: [{ secretRef: { name: cacti-s3, optional: true } }]
          resources: { requests: { cpu: "8", memory: 8Gi } }
