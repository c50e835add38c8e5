# Actors over gRPC, spread over the cluster's nodes: `kubectl scale deployment/fuzzynav-actor
# --replicas=16`. Replicas share one command; each mixes --seed with the id the learner
# assigns, so they simulate different episodes.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: fuzzynav-actor
  labels:
    app.kubernetes.io/name: fuzzynav
    app.kubernetes.io/component: actor
spec:
  replicas: 4
  selector:
    matchLabels:
      app.kubernetes.io/name: fuzzynav
      app.kubernetes.io/component: actor
  template:
    metadata:
      labels:
        app.kubernetes.io/name: fuzzynav
        app.kubernetes.io/component: actor
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9465"
        prometheus.io/path: /metrics
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: fuzzynav
              app.kubernetes.io/component: actor
      containers:
        - name: actor
          image: fuzzynav:latest
          imagePullPolicy: IfNotPresent
          command: ["actor"]
          args:
            - --learner
            - http://fuzzynav-learner:50051
            - --transport
            - grpc
            - --env
            - "4"
            - --envs
            - "16"
            - --horizon
            - "64"
            - --seed
            - "11"
            - --metrics
            - 0.0.0.0:9465
            - --name
            - $(POD_NAME)
          env:
            - name: POD_NAME
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: FUZZYNAV_TOKEN
              valueFrom:
                secretKeyRef:
                  name: fuzzynav-token
                  key: token
            - name: RUST_LOG
              value: info
          ports:
            - name: metrics
              containerPort: 9465
          resources:
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
