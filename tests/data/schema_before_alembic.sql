-- the schema main (fdd7690) made with create_all, before Alembic: tests/test_migrations.py upgrades it
CREATE TABLE scenes (
	id VARCHAR(64) NOT NULL, 
	format VARCHAR(8) NOT NULL, 
	entry TEXT NOT NULL, 
	size_bytes INTEGER NOT NULL, 
	summary JSON NOT NULL, 
	created_at FLOAT NOT NULL, 
	PRIMARY KEY (id)
);
CREATE TABLE workers (
	id VARCHAR(64) NOT NULL, 
	hostname VARCHAR(255) NOT NULL, 
	pid INTEGER NOT NULL, 
	proc_start VARCHAR(32) NOT NULL, 
	started_at FLOAT NOT NULL, 
	heartbeat_at FLOAT NOT NULL, 
	job_id VARCHAR(32), 
	stopped BOOLEAN NOT NULL, 
	PRIMARY KEY (id)
);
CREATE TABLE scene_owners (
	scene_id VARCHAR(64) NOT NULL, 
	owner VARCHAR(64) NOT NULL, 
	created_at FLOAT NOT NULL, 
	PRIMARY KEY (scene_id, owner), 
	FOREIGN KEY(scene_id) REFERENCES scenes (id)
);
CREATE TABLE bakes (
	id VARCHAR(32) NOT NULL, 
	owner VARCHAR(64) NOT NULL, 
	scene_id VARCHAR(64) NOT NULL, 
	cache_key VARCHAR(64) NOT NULL, 
	request JSON NOT NULL, 
	status VARCHAR(16) NOT NULL, 
	progress FLOAT NOT NULL, 
	stage TEXT, 
	error_code VARCHAR(64), 
	error_message TEXT, 
	stats JSON, 
	output_id VARCHAR(32) NOT NULL, 
	cached BOOLEAN NOT NULL, 
	cancel_requested BOOLEAN NOT NULL, 
	attempts INTEGER NOT NULL, 
	worker_id VARCHAR(64), 
	claim_token VARCHAR(32), 
	heartbeat_at FLOAT, 
	created_at FLOAT NOT NULL, 
	started_at FLOAT, 
	finished_at FLOAT, 
	updated_at FLOAT NOT NULL, 
	PRIMARY KEY (id), 
	FOREIGN KEY(scene_id) REFERENCES scenes (id)
);
CREATE INDEX ix_bakes_owner ON bakes (owner);
CREATE INDEX ix_bakes_claim_token ON bakes (claim_token);
CREATE INDEX ix_bakes_cache_key ON bakes (cache_key);
CREATE INDEX ix_bakes_status ON bakes (status);
CREATE INDEX ix_bakes_created_at ON bakes (created_at);
CREATE INDEX ix_bakes_scene_id ON bakes (scene_id);
