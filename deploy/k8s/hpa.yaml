# Scales on the requests waiting in each replica's admission queue (the echovla_queue_depth gauge
# of /metrics, served to the HPA as a per-pod custom metric by the Prometheus adapter:
# prometheus-adapter.yaml). A replica runs one job at a time, so its queue depth is the work it
# is behind by; the target below comes from measured throughput (docs/deploy.md, "Sizing the
# autoscaler"). Each new replica needs a free GPU: maxReplicas is the number of cards.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: echovla
  labels:
    app.kubernetes.io/name: echovla
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: echovla
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Pods
      pods:
        metric:
          name: echovla_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
  behavior:
    scaleUp:
      # A new replica takes minutes (a GPU node, the image, the checkpoint load): add them quickly.
      stabilizationWindowSeconds: 30
      policies:
        - type: Pods
          value: 2
          periodSeconds: 60
    scaleDown:
      # Remove slowly: a replica removed too early has to be loaded again at the next peak.
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 300
