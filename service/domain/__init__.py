"""The job domain: settings, the job store and its Redis keys, the queue, storage, webhooks and the
public view of a job. The worker and the HTTP face import it; it loads no web framework and no torch."""
