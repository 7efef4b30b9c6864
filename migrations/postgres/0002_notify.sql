-- Workers wake on LISTEN aobake_jobs instead of polling: a new or re-queued job notifies.
CREATE FUNCTION aobake_notify_job() RETURNS trigger AS $$
BEGIN
    IF NEW.status = 'queued' THEN
        PERFORM pg_notify('aobake_jobs', NEW.device);
    END IF;
    IF NEW.cancel_requested <> 0 THEN
        PERFORM pg_notify('aobake_cancel', NEW.id);
    END IF;
    RETURN NULL;
END;
$$ LANGUAGE plpgsql;

CREATE TRIGGER jobs_notify AFTER INSERT OR UPDATE OF status, cancel_requested ON jobs
    FOR EACH ROW EXECUTE FUNCTION aobake_notify_job();
