# Voluntary disruptions (node drains, cluster upgrades) take at most one replica at a time; each
# evicted pod drains its requests (terminationGracePeriodSeconds in deployment.yaml).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: echovla
  labels:
    app.kubernetes.io/name: echovla
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: echovla
  # A pod that never became ready (a failed load) may be evicted without waiting for the budget.
  unhealthyPodEvictionPolicy: AlwaysAllow
