-- Nodes LISTEN instead of polling: a new or re-queued job wakes idle workers (aobake_jobs), a
-- cancel request reaches the worker holding the job (aobake_cancel), and a job's end reaches
-- the API node whose synchronous client waits for it (aobake_done).
CREATE FUNCTION aobake_notify_job() RETURNS trigger AS $$
BEGIN
    IF NEW.status = 'queued' THEN
        PERFORM pg_notify('aobake_jobs', NEW.device);
    END IF;
    IF NEW.cancel_requested <> 0 THEN
        PERFORM pg_notify('aobake_cancel', NEW.id);
    END IF;
    IF NEW.status IN ('succeeded', 'failed', 'cancelled')
        AND (TG_OP = 'INSERT' OR OLD.status IS DISTINCT FROM NEW.status) THEN
        PERFORM pg_notify('aobake_done', NEW.id);
    END IF;
    RETURN NULL;
END;
$$ LANGUAGE plpgsql;

CREATE TRIGGER jobs_notify AFTER INSERT OR UPDATE OF status, cancel_requested ON jobs
    FOR EACH ROW EXECUTE FUNCTION aobake_notify_job();
