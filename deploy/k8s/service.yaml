# One stable address for the replicas that are ready (/ready = 200). kube-proxy spreads TCP
# connections, not requests; least-connections per request and car-sticky WebSocket sessions come
# from a proxy in front (deploy/nginx, docs/deploy.md).
apiVersion: v1
kind: Service
metadata:
  name: echovla
  labels:
    app.kubernetes.io/name: echovla
spec:
  type: ClusterIP
  # HTTP requests carry everything they need: any replica takes any request (docs/deploy.md).
  sessionAffinity: None
  selector:
    app.kubernetes.io/name: echovla
  ports:
    - name: http
      port: 80
      targetPort: http
      protocol: TCP
---
# The pods' own addresses (no virtual IP), for a proxy that balances over replicas itself, such as
# deploy/nginx/echovla.conf run in the cluster (its upstream lists the pod addresses).
apiVersion: v1
kind: Service
metadata:
  name: echovla-replicas
  labels:
    app.kubernetes.io/name: echovla
spec:
  clusterIP: None
  selector:
    app.kubernetes.io/name: echovla
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
