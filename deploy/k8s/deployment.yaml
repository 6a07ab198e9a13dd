# echovla: one replica per GPU. Each pod serves one model copy on one card; more throughput means
# more pods (the HorizontalPodAutoscaler in hpa.yaml), not more GPUs per pod. See docs/deploy.md.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: echovla
  labels:
    app.kubernetes.io/name: echovla
    app.kubernetes.io/component: inference
spec:
  replicas: 2
  revisionHistoryLimit: 3
  selector:
    matchLabels:
      app.kubernetes.io/name: echovla
  strategy:
    type: RollingUpdate
    rollingUpdate:
      # A new pod needs a free GPU: with every card busy, set maxSurge: 0 and maxUnavailable: 1.
      maxSurge: 1
      maxUnavailable: 0
  template:
    metadata:
      labels:
        app.kubernetes.io/name: echovla
        app.kubernetes.io/component: inference
      annotations:
        # For Prometheus' usual `kubernetes-pods` scrape job; prometheus-adapter.yaml reads the
        # series it collects (echovla_queue_depth) for the autoscaler.
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Must exceed everything between SIGTERM and exit, or the kubelet's SIGKILL cuts the drain:
      # preStop sleep (5) + --drain-timeout-s (30) + the server's hard stop after the drain (5) +
      # the model worker's stop (at most 10) = 50 s, plus margin. tests/deploy_manifests.rs checks it.
      terminationGracePeriodSeconds: 60
      # The checkpoint is read-only and the process writes nothing: no service account token needed.
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: echovla
          # Built from deploy/docker/Dockerfile (CUDA build, `cargo build --release --features cuda`).
          image: registry.example.com/echovla:0.1.0-cuda
          imagePullPolicy: IfNotPresent
          args:
            - serve
            - --model
            - /models/Qwen2.5-Omni-3B
            - --served-model-name
            - echovla
            - --device
            - cuda
            - --dtype
            - bf16
            # Every interface inside the pod: the Service and the kubelet's probes reach it there.
            - --host
            - 0.0.0.0
            - --port
            - "8080"
            - --queue-capacity
            - "16"
            - --drain-timeout-s
            - "30"
            - --log-json
          env:
            - name: RUST_LOG
              value: info
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          # /health answers 200 as soon as the process listens (also while the model loads);
          # /ready answers 503 while the model loads and while the server drains.
          startupProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            # Loading a 3B checkpoint from a network volume: up to 10 min before the pod is restarted.
            failureThreshold: 120
          readinessProbe:
            httpGet:
              path: /ready
              port: http
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 10
            timeoutSeconds: 5
            failureThreshold: 3
          lifecycle:
            # Lets the endpoint controller and the proxies drop this pod before the server stops
            # accepting connections (the sleep action needs no shell in the image).
            preStop:
              sleep:
                seconds: 5
          resources:
            requests:
              cpu: "4"
              memory: 24Gi
              nvidia.com/gpu: 1
            limits:
              memory: 32Gi
              nvidia.com/gpu: 1
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: models
              mountPath: /models
              readOnly: true
            - name: tmp
              mountPath: /tmp
      volumes:
        # The checkpoint directory (Hugging Face layout) on a read-only-many volume: pvc.yaml.
        # On a single GPU node, a hostPath works instead:
        #   hostPath: {path: /srv/models, type: Directory}
        - name: models
          persistentVolumeClaim:
            claimName: echovla-models
            readOnly: true
        - name: tmp
          emptyDir:
            sizeLimit: 1Gi
      # GPU nodes usually carry this taint (NVIDIA's GPU operator and the managed clouds set it).
      tolerations:
        - key: nvidia.com/gpu
          operator: Exists
          effect: NoSchedule
      # Spread replicas over nodes, so that one node's loss takes few of them.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: echovla
