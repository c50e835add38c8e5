# The learner: one replica (it owns the run), its run directory on a PersistentVolumeClaim so
# a rescheduled pod resumes from the checkpoint, and a Service for actors, policy queries
# and Prometheus.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: fuzzynav-runs
  labels:
    app.kubernetes.io/name: fuzzynav
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 5Gi
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fuzzynav-learner
  labels:
    app.kubernetes.io/name: fuzzynav
    app.kubernetes.io/component: learner
spec:
  replicas: 1
  strategy:
    type: Recreate   # never two learners on one run directory
  selector:
    matchLabels:
      app.kubernetes.io/name: fuzzynav
      app.kubernetes.io/component: learner
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fuzzynav
        app.kubernetes.io/component: learner
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9464"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      terminationGracePeriodSeconds: 60   # SIGTERM: checkpoint, stop the local actor
      containers:
        - name: learner
          image: fuzzynav:latest
          imagePullPolicy: IfNotPresent
          command: ["/bin/sh", "-c"]
          args:
            - >-
              if [ -f /data/run/checkpoint/learner.json ] || [ -f /data/run/checkpoint.old/learner.json ];
              then exec learner train --resume /data/run --grpc 0.0.0.0:50051 --metrics 0.0.0.0:9464 --quiet;
              else exec learner train --config /etc/fuzzynav/run.toml --run-dir /data/run --grpc 0.0.0.0:50051 --metrics 0.0.0.0:9464 --quiet;
              fi
          env:
            - name: FUZZYNAV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: fuzzynav-token
                  key: token
            - name: RUST_LOG
              value: info
          ports:
            - name: grpc
              containerPort: 50051
            - name: metrics
              containerPort: 9464
          readinessProbe:
            grpc:
              port: 50051
              service: fuzzynav.v1.Policy
            periodSeconds: 10
          livenessProbe:
            grpc:
              port: 50051
            initialDelaySeconds: 30
            periodSeconds: 20
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 8Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: runs
              mountPath: /data
            - name: run-config
              mountPath: /etc/fuzzynav
              readOnly: true
            # iceoryx2 between the learner and its local actor: /dev/shm in memory, sized
            # for rollouts and policy samples (the container runtime's default is 64 MB).
            - name: dshm
              mountPath: /dev/shm
      volumes:
        - name: runs
          persistentVolumeClaim:
            claimName: fuzzynav-runs
        - name: run-config
          configMap:
            name: fuzzynav-run
        - name: dshm
          emptyDir:
            medium: Memory
            sizeLimit: 1Gi
---
apiVersion: v1
kind: Service
metadata:
  name: fuzzynav-learner
  labels:
    app.kubernetes.io/name: fuzzynav
    app.kubernetes.io/component: learner
spec:
  selector:
    app.kubernetes.io/name: fuzzynav
    app.kubernetes.io/component: learner
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: grpc
    - name: metrics
      port: 9464
      targetPort: metrics
