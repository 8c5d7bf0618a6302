"""The harness the tests and the benchmarks share: free ports, waits, the processes of a deployment
(redis-server, the API, workers), an S3 server, the in-process stack, the reliability run and the
hostile-upload corpus. Nothing here is imported by the service itself."""
