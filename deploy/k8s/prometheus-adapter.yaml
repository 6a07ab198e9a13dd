# The rule that turns echovla's queue gauge into the per-pod custom metric hpa.yaml scales on, for
# the Prometheus adapter (kubernetes-sigs/prometheus-adapter). With its Helm chart, pass the same
# rule under `rules.custom` in the chart's values instead of this ConfigMap; without the chart,
# mount this ConfigMap as the adapter's --config file. Prometheus must scrape the pods (the
# prometheus.io/* annotations in deployment.yaml, or a PodMonitor of the Prometheus operator) and
# keep the `namespace` and `pod` labels on the series.
#
# Check it: kubectl get --raw \
#   "/apis/custom.metrics.k8s.io/v1beta1/namespaces/default/pods/*/echovla_queue_depth"
apiVersion: v1
kind: ConfigMap
metadata:
  name: prometheus-adapter-echovla
  labels:
    app.kubernetes.io/name: echovla
data:
  config.yaml: |
    rules:
      - seriesQuery: 'echovla_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: "namespace"}
            pod: {resource: "pod"}
        name:
          matches: "^echovla_queue_depth$"
          as: "echovla_queue_depth"
        # Smoothed over a minute: the gauge jumps with every admitted and finished job.
        metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
